"""Executing grips in the simulator and scoring the result, as two separate steps.

``GripExecutor`` runs grips and records what each did (images, particles, fingers): it knows
nothing about goals. ``score`` compares a recorded rollout with a goal afterwards. deform-eval,
the lerobot-eval env and any planner that needs the true simulator (an oracle) share both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eval.metrics import chamfer_both, image_mse


@dataclass
class GripRecord:
    action: np.ndarray  # (4,) float64, as executed (clipped to the workspace)
    image: np.ndarray  # out_size^2 x 3 uint8, after the grip
    particles: np.ndarray  # (N, 3) after the grip
    fingers: tuple  # finger_cylinders() at the most closed step


@dataclass
class Rollout:
    start_image: np.ndarray
    start_particles: np.ndarray
    grips: list[GripRecord] = field(default_factory=list)

    @property
    def final_image(self) -> np.ndarray:
        return self.grips[-1].image if self.grips else self.start_image

    @property
    def states(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(image, particles) before the first grip and after each grip."""
        return [(self.start_image, self.start_particles)] + [(g.image, g.particles) for g in self.grips]


class GripExecutor:
    """The simulator seen as: reset, then execute grips one at a time, observing after each."""

    def __init__(self, sim, out_size: int):
        self.sim, self.out_size = sim, out_size

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        from deform_dataset.render import downsample

        return downsample(self.sim.render(), self.out_size), self.sim.particles()

    def start(self) -> Rollout:
        self.sim.reset()
        return Rollout(*self.observe())

    def grip(self, rollout: Rollout, action, where: str) -> GripRecord:
        """One grip; the fingers are captured at the end of the closing phase."""
        closed = {}
        close_steps = self.sim.grip_cfg.close_steps

        def on_step(step: int) -> None:
            if step == close_steps - 1:
                closed["fingers"] = self.sim.finger_cylinders()

        action = clip_to_workspace(action, self.sim.grip_cfg)
        self.sim.grip(action, on_step=on_step, where=where)
        record = GripRecord(action, *self.observe(), closed.get("fingers"))
        rollout.grips.append(record)
        return record

    def run(self, actions, where: str) -> Rollout:
        ro = self.start()
        for j, a in enumerate(actions):
            self.grip(ro, a, where=f"{where}, grip {j + 1}")
        return ro

    def imap(self, fn, jobs: list[tuple]):
        """fn(executor, *job) for each job, in order, as they finish; `fn` a module-level function
        or a method of this class (eval/executors.py runs them in other processes)."""
        return (fn(self, *job) for job in jobs)

    def run_many(self, jobs: list[tuple]) -> list[Rollout]:
        """[(actions, where)] -> their rollouts, in order."""
        return list(self.imap(GripExecutor.run, jobs))

    def close(self, failed: bool = False) -> None:
        """Let go of what the executor started (worker processes, a Ray session): nothing here.
        failed: the run stopped on an error or Ctrl-C, so work under way is not waited for."""

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(failed=exc_type is not None)


def clip_to_workspace(action, grip_cfg) -> np.ndarray:
    """(4,) float64 inside the workspace. Float32 storage rounds a bound like r = -pi/2 just past
    it (-1.5707963705 < -1.5707963268), and planners sample up to the bounds: clip in float64."""
    lo = np.array([r[0] for r in grip_cfg.ranges.values()], np.float64)
    hi = np.array([r[1] for r in grip_cfg.ranges.values()], np.float64)
    a = np.asarray(action, np.float64).reshape(4)
    if not np.isfinite(a).all():
        raise ValueError(f"grip action {a.tolist()} is not finite")
    return np.clip(a, lo, hi)


def state_metrics(image, particles, goal) -> dict:
    """chamfer_sq, chamfer_l2 (particles) and image_mse of one state against a goal."""
    return chamfer_both(particles, goal.particles) | {"image_mse": image_mse(image, goal.image_224)}


def score(rollout: Rollout, goal) -> list[dict]:
    """Metrics against the goal before the first grip and after each grip (the last is the result)."""
    return [state_metrics(image, particles, goal) for image, particles in rollout.states]
