"""Grip episodes: the grip distribution and one simulated episode with everything it records."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from deform_dataset.config import GripConfig, RenderConfig
from deform_dataset.render import downsample
from deform_dataset.sim import GripAction, PlasticineSim

STATE_NAMES = ["x", "y", "z", "r", "gap"]
ACTION_NAMES = list(GripAction.NAMES)


def sample_grip(rng: np.random.Generator, grip: GripConfig) -> GripAction:
    """The training distribution: midpoint ~ N(0, sample_xy_std) clipped to the workspace,
    fingertip height ~ U(sample_z_range), rotation ~ U(r_range). The fingers close to
    `closed_gap` (surfaces 6 cm apart on a 20 cm cube), so nearly every grip squeezes."""
    x, y = np.clip(rng.normal(0.0, grip.sample_xy_std, 2), grip.x_range[0], grip.x_range[1])
    z = rng.uniform(*grip.sample_z_range)
    r = rng.uniform(*grip.r_range)
    return GripAction(float(x), float(np.clip(y, *grip.y_range)), float(z), float(r))


@dataclass
class Episode:
    """Everything one episode records. G grips, S = G * grip.steps control steps."""

    seed: int
    grip_actions: np.ndarray  # float32 (G, 4): x, y, z, r
    particles: np.ndarray  # float32 (G + 1, N, 3): before grip 1, after each grip (world frame)
    grip_frames: np.ndarray  # int (G + 1,): which control-rate frames are the grip boundaries
    frame_images: np.ndarray  # uint8 (S + 1, H, W, 3), H = render.out_size
    frame_states: np.ndarray  # float32 (S + 1, 5): x, y, z, r, gap of the gripper after each step

    @property
    def grip_images(self) -> np.ndarray:
        return self.frame_images[self.grip_frames]

    @property
    def grip_states(self) -> np.ndarray:
        return self.frame_states[self.grip_frames]

    @property
    def frame_actions(self) -> np.ndarray:
        """Position command of each control step = the next frame's gripper state (last: hold)."""
        return np.concatenate([self.frame_states[1:], self.frame_states[-1:]]).astype(np.float32)

    @property
    def grip_level_actions(self) -> np.ndarray:
        """Action of grip boundary k = grip k; the last boundary repeats the last grip (no-op: unused)."""
        return np.concatenate([self.grip_actions, self.grip_actions[-1:]]).astype(np.float32)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("grip_actions", "particles", "grip_frames", "frame_images", "frame_states")} | {
            "seed": np.array(self.seed)}

    @classmethod
    def from_arrays(cls, a) -> "Episode":
        return cls(seed=int(a["seed"]), **{k: a[k] for k in ("grip_actions", "particles", "grip_frames", "frame_images", "frame_states")})


def simulate_episode(sim: PlasticineSim, seed: int, grips: int, render: RenderConfig,
                     actions: np.ndarray | None = None, where: str = "episode",
                     clock: dict[str, float] | None = None) -> Episode:
    """Reset the cube and apply `grips` grips drawn from the seed (or the given actions).
    `clock`, if given, gets the seconds spent rendering added to its "render_s"."""
    rng = np.random.default_rng(seed)
    clock = {} if clock is None else clock
    clock.setdefault("render_s", 0.0)

    def image() -> np.ndarray:
        t = time.perf_counter()
        out = downsample(sim.render(), render.out_size)
        clock["render_s"] += time.perf_counter() - t
        return out

    sim.reset()
    images = [image()]
    states = [sim.gripper_state()]
    particles = [sim.particles()]
    grip_frames, applied = [0], []
    for g in range(grips):
        action = GripAction.from_array(actions[g]) if actions is not None else sample_grip(rng, sim.grip_cfg)

        def record(step: int) -> None:
            images.append(image())
            states.append(sim.gripper_state())

        sim.grip(action, on_step=record, where=f"{where} (seed {seed}) grip {g}")
        applied.append(action.to_array())
        particles.append(sim.particles())
        grip_frames.append(len(images) - 1)
    return Episode(seed=seed, grip_actions=np.stack(applied).astype(np.float32), particles=np.stack(particles),
                   grip_frames=np.array(grip_frames), frame_images=np.stack(images),
                   frame_states=np.stack(states).astype(np.float32))


def extent_along(points: np.ndarray, r: float) -> tuple[float, float]:
    """Extent of a cloud along the grip axis at angle r, and across it (metres)."""
    axis = np.array([math.cos(r), math.sin(r)])
    along, across = points[:, :2] @ axis, points[:, :2] @ np.array([-axis[1], axis[0]])
    return float(np.ptp(along)), float(np.ptp(across))
