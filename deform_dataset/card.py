"""Fill the dataset card template (cards/dataset_card.md): {{name}} placeholders."""

from __future__ import annotations

import json
import re


def fill(template: str, values: dict[str, str]) -> str:
    missing = sorted(set(re.findall(r"{{(\w+)}}", template)) - set(values))
    if missing:
        raise KeyError(f"card template has placeholders with no value: {missing}")
    return re.sub(r"{{(\w+)}}", lambda m: str(values[m.group(1)]), template)


def fill_dataset_card(template: str, cfg, counts: dict, command: str, splits: dict) -> str:
    """cfg: the ExportConfig; splits: meta/info.json's splits (export.splits), passed in so this
    module does not import the export that imports it."""
    sim, grip, mat = cfg.sim, cfg.grip, cfg.sim.material
    return fill(template, {
        "repo_id": cfg.repo_id,
        "episodes": cfg.episodes,
        "splits": json.dumps(splits),
        "grips": cfg.grips,
        "grip_frames": counts["grip_frames"],
        "frames_sibling": (f"Its sibling `<this folder>_frames` is the **control-rate** dataset of the same episodes "
                           f"(every\nenv step, {counts['control_frames']} frames, {cfg.episode.fps} fps)." if cfg.frames else
                           "No control-rate dataset was written with it (`--frames=false`): the control-rate column\n"
                           "below describes what `deform-export` writes to `<this folder>_frames` by default."),
        "fps": cfg.episode.fps,
        "grip_fps": cfg.episode.grip_fps,
        "grip_steps": grip.steps,
        "close_steps": grip.close_steps,
        "open_steps": grip.open_steps,
        "grip_seconds": f"{grip.steps / cfg.episode.fps:.2f}",
        "image_size": cfg.render.image_size,
        "out_size": cfg.render.out_size,
        "view_size": cfg.render.view_size,
        "n_particles": sim.n_particles,
        "grid_size": sim.grid_size,
        "dt": f"{sim.resolved_dt:.4g}",
        "dt_limit": f"{sim.dt_limit:.4g}",
        "substeps": sim.substeps,
        "youngs_modulus": mat.youngs_modulus,
        "poisson_ratio": mat.poisson_ratio,
        "yield_stress": mat.yield_stress,
        "density": mat.density,
        "cube_size": sim.cube_size,
        "finger_radius": grip.finger_radius,
        "finger_length": grip.finger_length,
        "closed_gap": grip.closed_gap,
        "x_range": list(grip.x_range), "y_range": list(grip.y_range),
        "z_range": list(grip.z_range), "r_range": [round(v, 4) for v in grip.r_range],
        "sample_xy_std": grip.sample_xy_std,
        "sample_z_range": list(grip.sample_z_range),
        "seed": cfg.seed,
        "command": command,
        "config_json": json.dumps(cfg.fingerprint(), indent=2),
    })
