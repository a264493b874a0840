"""`deform-merge`: put deform-export shards (`--episode_range` / `--shard`) back into one dataset.

    deform-merge --shards=out/shard-0,out/shard-1 --root=outputs/datasets/plasticine_grips

LeRobot's `aggregate_datasets` merges frames, videos, episode metadata and stats. What it does
not know about is added here: the particle sidecar (`particles/episode_XXXXXX.npz`, renumbered),
`meta/deform_sim.json`, the train/val splits and the card. Shards made with other simulator,
grip, render or episode settings are refused, and so are gaps or overlaps between their
episodes. The result holds the same frames, episode indices, splits and sidecar as one export
of all the episodes. Like deform-export, nothing appears at --root until everything succeeded.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import draccus

from deform_dataset.config import export_settings_with_defaults
from deform_dataset.export import SIM_META, ExportConfig, check_target, episode_file, splits, write_card


@dataclass
class MergeConfig:
    shards: str = ""  # comma-separated shard roots (grip-level datasets written by deform-export), any order
    root: Path = Path("outputs/datasets/plasticine_grips")
    repo_id: str = "local/plasticine_grips"
    overwrite: bool = False


@dataclass
class Shard:
    root: Path
    meta: dict  # its meta/deform_sim.json

    @property
    def seed(self) -> int:
        return self.meta["export"]["seed"]

    @property
    def episodes(self) -> int:
        return self.meta["episodes"]

    @property
    def n_val(self) -> int:
        start, end = (int(v) for v in self.meta["splits"].get("val", "0:0").split(":"))
        return end - start

    @property
    def frames_root(self) -> Path:
        return self.root.with_name(self.root.name + "_frames")


def read_shard(root: Path) -> Shard:
    path = root / SIM_META
    if not path.is_file():
        raise FileNotFoundError(f"--shards: {root} is not a deform-export dataset (no {SIM_META})")
    return Shard(root, json.loads(path.read_text()))


def check_compatible(shards: list[Shard]) -> None:
    """Same export settings except the seed; episodes contiguous; validation episodes only at the end."""
    ref = shards[0]
    for s in shards[1:]:
        a = dict(export_settings_with_defaults(ref.meta["export"], str(ref.root / SIM_META)), seed=None)
        b = dict(export_settings_with_defaults(s.meta["export"], str(s.root / SIM_META)), seed=None)
        if a != b:
            diff = _differences(a, b)
            raise ValueError(f"--shards: {s.root} was made with other settings than {ref.root} "
                             f"({'; '.join(diff[:5])}); refusing to merge them")
    for prev, s in zip(shards, shards[1:]):
        if s.seed != prev.seed + prev.episodes:
            raise ValueError(f"--shards: {prev.root} holds episodes with seeds {prev.seed}..{prev.seed + prev.episodes - 1} "
                             f"but the next shard {s.root} starts at seed {s.seed}: "
                             f"{'overlapping' if s.seed < prev.seed + prev.episodes else 'missing'} episodes")
        if prev.n_val and s.episodes > s.n_val:
            raise ValueError(f"--shards: {prev.root} has validation episodes but the later shard {s.root} has "
                             "training episodes: the shards do not come from one export's split")
    if len({s.frames_root.is_dir() for s in shards}) > 1:
        raise ValueError("--shards: some shards have a control-rate dataset (<shard>_frames) and some do not")


def _differences(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{prefix}{k}.")]
    return [] if a == b else [f"{prefix[:-1]}: {a!r} vs {b!r}"]


def merged_config(shards: list[Shard], cfg: MergeConfig) -> ExportConfig:
    """The ExportConfig of one export of all the shards' episodes."""
    fields = shards[0].meta["export"] | {"seed": shards[0].seed, "root": str(cfg.root), "repo_id": cfg.repo_id,
                                         "episodes": sum(s.episodes for s in shards),
                                         "val_episodes": sum(s.n_val for s in shards)}
    return draccus.decode(ExportConfig, fields)


def merge(cfg: MergeConfig, command: str = "deform-merge") -> dict:
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(p.strip()) for p in cfg.shards.split(",") if p.strip()]
    if len(roots) < 2:
        raise ValueError(f"--shards={cfg.shards!r}: expected at least two comma-separated shard folders")
    shards = sorted((read_shard(r) for r in roots), key=lambda s: s.seed)
    check_compatible(shards)
    full = merged_config(shards, cfg)
    root = Path(cfg.root)
    check_target(root, cfg.overwrite, "--root")
    has_frames = shards[0].frames_root.is_dir()
    if has_frames:
        check_target(full.frames_root, cfg.overwrite, "--root (its control-rate sibling)")
    staging = root.with_name(f".{root.name}.merging")
    if staging.exists():  # a merge that did not finish: nothing in it is worth keeping
        shutil.rmtree(staging)
    staging.mkdir(parents=True)

    parts = [("grip", cfg.repo_id, [s.root for s in shards], root)]
    if has_frames:
        parts.insert(0, ("frames", cfg.repo_id + "_frames", [s.frames_root for s in shards], full.frames_root))
    n_frames = {}
    for name, repo_id, sources, _ in parts:
        aggregate_datasets([repo_id] * len(sources), repo_id, roots=sources, aggr_root=staging / name)
        info_path = staging / name / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info["splits"] = splits(full)  # aggregate_datasets calls everything "train"
        info_path.write_text(json.dumps(info, indent=4))
        n_frames[name] = info["total_frames"]

    grip = staging / "grip"
    (grip / "particles").mkdir()
    offset = 0
    for s in shards:
        for i in range(s.episodes):
            src = episode_file(s.root / "particles", i)
            if not src.is_file():
                raise FileNotFoundError(f"--shards: {src} is missing (the shard's particle sidecar is incomplete)")
            shutil.copyfile(src, episode_file(grip / "particles", offset + i))
        offset += s.episodes
    meta = shards[0].meta | {"export": full.fingerprint(), "episodes": full.episodes, "splits": splits(full)}
    (grip / SIM_META).write_text(json.dumps(meta, indent=2))
    counts = {"grip_frames": n_frames["grip"], "control_frames": n_frames.get("frames", 0)}
    write_card(full, grip, counts, command)

    for name, _, _, target in parts:  # the frames dataset first, the grip-level dataset last
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging / name, target)
    shutil.rmtree(staging)
    return {"root": str(root), "frames_root": str(full.frames_root) if has_frames else None,
            "episodes": full.episodes, "shards": len(shards), **counts}


def main() -> None:
    cfg = draccus.parse(config_class=MergeConfig, args=sys.argv[1:])
    try:
        summary = merge(cfg, " ".join(["deform-merge", *sys.argv[1:]]))
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise SystemExit(f"deform-merge: error: {e}") from None
    print(f"merged {summary['shards']} shards: {summary['episodes']} episodes into {summary['root']}"
          + (f" and {summary['frames_root']}" if summary["frames_root"] else ""))


if __name__ == "__main__":
    main()
