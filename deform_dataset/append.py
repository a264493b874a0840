"""Appending episodes to a grip-level dataset: deform-collect's on-policy rounds, more random
episodes, deform-augment's transformed copies. The train split grows, val stays the source's, and
meta/deform_sim.json counts only simulated grips as interaction time."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from deform_dataset.config import export_settings_with_defaults
from deform_dataset.export import SIM_META, episode_file


def parse_ranges(spec: str) -> list[int]:
    out = []
    for part in str(spec).split(","):
        a, b = part.split(":")
        out.extend(range(int(a), int(b)))
    return out


def format_ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 6] -> "0:3,5:7" (meta/info.json's split notation)."""
    parts, start = [], None
    for i, k in enumerate(indices):
        if start is None:
            start = k
        if i + 1 == len(indices) or indices[i + 1] != k + 1:
            parts.append(f"{start}:{k + 1}")
            start = None
    return ",".join(parts)


def interaction(meta: dict, info: dict) -> dict:
    """Simulated grips of the train split and their minutes of interaction (grip.steps / episode.fps s each)."""
    export = meta["export"]
    train = parse_ranges(info["splits"]["train"])
    collected = meta.get("collected", {})
    grips_per_episode = {**{i: export["grips"] for i in train}, **{int(k): v for k, v in collected.get("grips", {}).items()}}
    grips = sum(grips_per_episode[i] for i in train)
    seconds = export["grip"]["close_steps"] + export["grip"]["open_steps"]
    return {"train_grips": grips, "minutes": round(grips * seconds / export["episode"]["fps"] / 60, 2)}


def append_episodes(src: Path, extra: Path, out: Path, provenance: dict, repo_id: str | None = None,
                    simulated_grips: int | None = None) -> dict:
    """out = src's episodes, then extra's (all in the train split), with LeRobot's aggregate_datasets;
    the particle sidecar is renumbered and meta/deform_sim.json records the round and the interaction.
    simulated_grips: the interaction each appended episode counts (None: extra's grips per episode;
    0 for episodes that were derived, not simulated, like deform-augment's)."""
    from lerobot.datasets.aggregate import aggregate_datasets

    src, extra, out = Path(src), Path(extra), Path(out)
    meta, info = json.loads((src / SIM_META).read_text()), json.loads((src / "meta" / "info.json").read_text())
    extra_meta = json.loads((extra / SIM_META).read_text())
    ours = export_settings_with_defaults(meta["export"], str(src / SIM_META))
    theirs = export_settings_with_defaults(extra_meta["export"], str(extra / SIM_META))
    for key in ("sim", "grip", "render", "episode"):
        if theirs[key] != ours[key]:
            raise ValueError(f"{extra / SIM_META}: {key} settings differ from {src / SIM_META}; cannot append")
    n_src, n_extra = int(info["total_episodes"]), int(extra_meta["episodes"])
    staging = out.with_name(f".{out.name}.merging")
    if staging.exists():
        shutil.rmtree(staging)
    aggregate_datasets(["local/source", "local/extra"], repo_id or f"local/{out.name}", roots=[src, extra],
                       aggr_root=staging)
    (staging / "particles").mkdir()
    for i in range(n_src):
        shutil.copy2(episode_file(src / "particles", i), episode_file(staging / "particles", i))
    for k in range(n_extra):
        shutil.copy2(episode_file(extra / "particles", k), episode_file(staging / "particles", n_src + k))
    splits = {"train": format_ranges(parse_ranges(info["splits"]["train"]) + list(range(n_src, n_src + n_extra)))}
    if "val" in info["splits"]:
        splits["val"] = info["splits"]["val"]
    info_path = staging / "meta" / "info.json"
    new_info = json.loads(info_path.read_text()) | {"splits": splits}
    info_path.write_text(json.dumps(new_info, indent=4))
    earlier = meta.get("collected", {"rounds": [], "grips": {}})
    per_episode = extra_meta["export"]["grips"] if simulated_grips is None else simulated_grips
    meta["collected"] = {
        "rounds": earlier["rounds"] + [provenance | {"episodes": f"{n_src}:{n_src + n_extra}"}],
        "grips": {**earlier["grips"], **{str(n_src + k): per_episode for k in range(n_extra)}}}
    meta["splits"], meta["episodes"] = splits, n_src + n_extra
    meta["interaction"] = interaction(meta, new_info)
    (staging / SIM_META).write_text(json.dumps(meta, indent=2))
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, out)
    return {"root": str(out), "episodes": n_src + n_extra, "collected": n_extra, **meta["interaction"]}
