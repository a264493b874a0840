"""`deform-augment`: the train episodes of a dataset under the scene's symmetries, rendered again.

    deform-augment --root=outputs/datasets/plasticine_grips --output_root=outputs/datasets/plasticine_grips_d4

The scene maps onto itself under the 8 symmetries of a square (D4: turns by multiples of 90 degrees
about the vertical axis through the cube's centre, and mirror images): the cube, the floor, gravity,
the MPM grid (its domain is centred on the cube), the isotropic material, and a gripper whose two
fingers are alike. So a recorded episode whose particles and grips are moved by one of them is an
episode the simulator could have recorded, up to its particle sampling (the moved cube has its
particles elsewhere inside the same cube). Each moved episode's images are rendered again from its
moved particles with the export's camera and light (turning the image itself would turn the light
too), the fingers parked where the export parks them between grips.

The output is the source's episodes, then the moved copies of its train split (val stays as it was),
appended like deform-collect's rounds. No grip is simulated, so the copies add no interaction time:
meta/deform_sim.json's "interaction" counts the source's simulated grips only.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deform_dataset.cli import parse, run_main
from deform_dataset.export import SIM_META, ExportConfig, check_target, episode_file

# Each element as the 2x2 matrix that moves world (x, y); z is left alone.
TRANSFORMS = {
    "rot90": ((0, -1), (1, 0)), "rot180": ((-1, 0), (0, -1)), "rot270": ((0, 1), (-1, 0)),
    "mirror_x": ((-1, 0), (0, 1)), "mirror_y": ((1, 0), (0, -1)),  # x -> -x; y -> -y
    "mirror_diag": ((0, 1), (1, 0)), "mirror_antidiag": ((0, -1), (-1, 0)),  # x <-> y; x <-> -y
}


@dataclass
class AugmentConfig:
    root: Path | None = None  # a grip-level dataset written by deform-export (or deform-collect)
    output_root: Path | None = None
    repo_id: str | None = None  # default: local/<output_root's name>
    transforms: str = "d4"  # "d4": all 7 besides the identity, or a comma-separated subset of TRANSFORMS
    overwrite: bool = False

    def names(self) -> list[str]:
        names = list(TRANSFORMS) if self.transforms == "d4" else [t.strip() for t in self.transforms.split(",")]
        unknown = [n for n in names if n not in TRANSFORMS]
        if unknown or not names or len(set(names)) != len(names):
            raise ValueError(f"--transforms={self.transforms!r}: expected 'd4' or distinct names from {list(TRANSFORMS)}")
        return names


def move_points(points: np.ndarray, name: str) -> np.ndarray:
    """(..., 3) world-frame points moved by one element (float32 in, float32 out)."""
    m = np.asarray(TRANSFORMS[name], dtype=np.float64)
    out = points.astype(np.float64)
    out[..., :2] = out[..., :2] @ m.T
    return out.astype(np.float32)


def move_grips(actions: np.ndarray, name: str) -> np.ndarray:
    """(G, 4) grips (x, y, z, r) moved by one element. The grip axis is a direction without a sign
    (the two fingers are alike), so the moved angle is wrapped back into [-pi/2, pi/2]."""
    m = np.asarray(TRANSFORMS[name], dtype=np.float64)
    a = actions.astype(np.float64)
    out = a.copy()
    out[:, :2] = a[:, :2] @ m.T
    axis = np.stack([np.cos(a[:, 3]), np.sin(a[:, 3])], axis=1) @ m.T
    r = np.arctan2(axis[:, 1], axis[:, 0])
    r = np.where(r > math.pi / 2, r - math.pi, np.where(r < -math.pi / 2, r + math.pi, r))
    out[:, 3] = np.clip(r, -math.pi / 2, math.pi / 2)
    return out.astype(np.float32)


def render_boundaries(sim, positions: np.ndarray, out_size: int) -> np.ndarray:
    """(G + 1, N, 3) world-frame particles -> (G + 1, S, S, 3) uint8: the export's grip-boundary
    frames, which show the fingers parked at home."""
    from deform_dataset.render import downsample

    images = []
    sim.park_fingers()  # they stay parked: only the particles change between frames
    for p in positions:
        sim.set_particles(p)
        images.append(downsample(sim.render(), out_size))
    return np.stack(images)


def check_symmetric(export_cfg: ExportConfig, where: str) -> None:
    """The moved grips must stay in the workspace and be as likely as the source's under the grip
    distribution (a Gaussian with one std for x and y, clipped to the workspace): otherwise the
    copies are not data the simulator could have recorded. The MPM domain and the camera are
    always centred on the cube."""
    g = export_cfg.grip
    if not (tuple(g.x_range) == tuple(g.y_range) and math.isclose(g.x_range[0], -g.x_range[1])):
        raise ValueError(f"{where}: grip.x_range={tuple(g.x_range)} and grip.y_range={tuple(g.y_range)} are not one "
                         "interval centred on 0: turned or mirrored grips would leave the workspace")
    if not (math.isclose(g.r_range[0], -math.pi / 2) and math.isclose(g.r_range[1], math.pi / 2)):
        raise ValueError(f"{where}: grip.r_range={tuple(g.r_range)} is not [-pi/2, pi/2]: a turned grip axis "
                         "could fall outside it")


def augment(cfg: AugmentConfig) -> dict:
    from deform_dataset.append import append_episodes, parse_ranges
    from deform_dataset.config import config_from_dict
    from deform_dataset.episodes import Episode
    from deform_dataset.export import write_datasets
    from deform_dataset.sim import PlasticineSim

    if cfg.root is None or cfg.output_root is None:
        raise ValueError("--root and --output_root are required")
    names = cfg.names()
    src, out = Path(cfg.root), Path(cfg.output_root)
    if not (src / SIM_META).is_file():
        raise FileNotFoundError(f"--root={src}: no {SIM_META} (not a deform-export dataset)")
    if src.resolve() == out.resolve():
        raise ValueError(f"--output_root={out} is --root: the source would be overwritten; choose another folder")
    check_target(out, cfg.overwrite, "--output_root")
    meta = json.loads((src / SIM_META).read_text())
    rounds = meta.get("collected", {}).get("rounds", [])
    if any("augmented" in r for r in rounds):
        raise ValueError(f"--root={src}: {SIM_META} says it already holds augmented copies; augment the dataset "
                         "they were made from instead")
    export_cfg = config_from_dict(ExportConfig, meta["export"], f"{src / SIM_META}: export")
    check_symmetric(export_cfg, str(src / SIM_META))
    train = parse_ranges(json.loads((src / "meta" / "info.json").read_text())["splits"]["train"])

    staging = out.with_name(f".{out.name}.staging")
    if staging.exists():
        shutil.rmtree(staging)
    (staging / "episodes").mkdir(parents=True)
    sim = PlasticineSim(export_cfg.sim, export_cfg.grip, export_cfg.render)
    home = sim.home_state()
    k = 0
    try:
        with tqdm(total=len(names) * len(train), desc="rendering moved episodes", unit="ep") as bar:
            for name in names:
                for i in train:
                    with np.load(episode_file(src / "particles", i)) as a:
                        positions, actions = a["positions"], a["actions"]
                    moved = move_points(positions, name)
                    ep = Episode(seed=i, grip_actions=move_grips(actions, name), particles=moved,
                                 grip_frames=np.arange(len(moved)),
                                 frame_images=render_boundaries(sim, moved, export_cfg.render.out_size),
                                 frame_states=np.broadcast_to(home, (len(moved), 5)).copy())
                    np.savez(episode_file(staging / "episodes", k), **ep.arrays())
                    k += 1
                    bar.update()
        part = ExportConfig(**{**{f: getattr(export_cfg, f) for f in ("sim", "grip", "render", "episode", "vcodec")},
                               "root": staging / "moved", "repo_id": f"local/{out.name}_moved", "episodes": k,
                               "val_episodes": 0, "grips": export_cfg.grips, "frames": False})
        write_datasets(part, staging / "episodes", staging / "moved", None)
        provenance = {"augmented": names, "source_episodes": meta["splits"]["train"],
                      "order": "for each transform in 'augmented', the source's train episodes in order"}
        summary = append_episodes(src, staging / "moved", out, provenance, cfg.repo_id, simulated_grips=0)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary | {"augmented": k}


def main() -> None:
    run_main("deform-augment", _main, sys.argv[1:])


def _main(argv: list[str]) -> None:
    summary = augment(parse(AugmentConfig, argv))
    print(f"wrote {summary['root']}: {summary['episodes']} episodes, {summary['augmented']} of them moved copies; "
          f"train split: {summary['train_grips']} simulated grips = {summary['minutes']} min of interaction")


if __name__ == "__main__":
    main()
