"""Simulator plumbing shared by deform-eval and the lerobot-eval env: configs from files, and
executing grips while recording what each one did."""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.metrics import chamfer_both, image_mse


def config_from_dict(cls, data: dict, where: str):
    """Rebuild a (nested) config dataclass from its asdict() form; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} field(s) {unknown}; known: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        hint = hints.get(key)
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = config_from_dict(hint, value, f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)  # JSON turned the tuple ranges into lists
        kwargs[key] = value
    return cls(**kwargs)


def read_dataset_sim_json(root: str | Path) -> dict | None:
    """The export's simulator parameters, `<root>/meta/deform_sim.json`, or None if absent.
    Returns {"sim": {...}, "grip": {...}, "render": {...}} (whichever the file holds)."""
    path = Path(root) / "meta" / "deform_sim.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    data = data.get("export", data)  # deform-export writes {"export": ExportConfig.fingerprint(), ...}
    if not any(k in data for k in ("sim", "grip", "render")):
        data = {"sim": data}  # a bare SimConfig dict
    return {k: data[k] for k in ("sim", "grip", "render") if k in data} | {"_path": str(path)}


@dataclass
class GripRecord:
    action: np.ndarray  # (4,)
    image: np.ndarray  # out_size^2 x 3 uint8, after the grip
    particles: np.ndarray  # (N, 3) after the grip
    fingers: tuple  # finger_cylinders() at the most closed step
    metrics: dict  # chamfer_sq, chamfer_l2, image_mse against the goal, after the grip


@dataclass
class Rollout:
    start_image: np.ndarray
    start_particles: np.ndarray
    start_metrics: dict
    grips: list[GripRecord] = field(default_factory=list)

    @property
    def final_image(self) -> np.ndarray:
        return self.grips[-1].image if self.grips else self.start_image

    @property
    def final_metrics(self) -> dict:
        return self.grips[-1].metrics if self.grips else self.start_metrics


def observe(sim, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    from deform_dataset.render import downsample

    return downsample(sim.render(), out_size), sim.particles()


def goal_metrics(image, particles, goal) -> dict:
    return chamfer_both(particles, goal.particles) | {"image_mse": image_mse(image, goal.image_224)}


def execute_grip(sim, action, goal, out_size: int, where: str) -> GripRecord:
    """One grip in the simulator; the fingers are captured at the end of the closing phase."""
    closed = {}
    close_steps = sim.grip_cfg.close_steps

    def on_step(step: int) -> None:
        if step == close_steps - 1:
            closed["fingers"] = sim.finger_cylinders()

    action = clip_to_workspace(action, sim.grip_cfg)
    sim.grip(action, on_step=on_step, where=where)
    image, particles = observe(sim, out_size)
    return GripRecord(action, image, particles, closed.get("fingers"), goal_metrics(image, particles, goal))


def clip_to_workspace(action, grip_cfg) -> np.ndarray:
    """(4,) float64 inside the workspace. Float32 storage rounds a bound like r = -pi/2 just past
    it (-1.5707963705 < -1.5707963268), and planners sample up to the bounds: clip in float64."""
    lo = np.array([r[0] for r in grip_cfg.ranges.values()], np.float64)
    hi = np.array([r[1] for r in grip_cfg.ranges.values()], np.float64)
    a = np.asarray(action, np.float64).reshape(4)
    if not np.isfinite(a).all():
        raise ValueError(f"grip action {a.tolist()} is not finite")
    return np.clip(a, lo, hi)


def start_rollout(sim, goal, out_size: int) -> Rollout:
    sim.reset()
    image, particles = observe(sim, out_size)
    return Rollout(image, particles, goal_metrics(image, particles, goal))
