"""The training data's grip sequences as CEM's first proposals (``policy.cem_prior``).

A world model is most right on the grips it was trained on, and those grips already reach a
spread of shapes, so CEM first scores every `horizon`-grip window of the training episodes
(plus the warm start, if any) and starts its Gaussian at their elites instead of at the centre
of the action box. The windows are read from a deform-export dataset when the policy is built
for training and kept in config.json (``cem_prior_actions``, dataset units), so a checkpoint
plans the same without its dataset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .simulator_meta import DATASET_SIM_FILE


def split_episodes(root: Path, split: str) -> list[int]:
    """Episode indices of meta/info.json's ``splits[split]`` ("a:b" ranges, comma-separated)."""
    info_path = Path(root) / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path} not found (--dataset.root={root})")
    splits = json.loads(info_path.read_text()).get("splits") or {}
    if split not in splits:
        raise ValueError(f"{info_path}: no {split!r} split in 'splits'={splits}")
    episodes = []  # deform_dataset.append.parse_ranges' notation, parsed here: the policy loads without deform_dataset
    for part in str(splits[split]).split(","):
        a, b = part.split(":")
        episodes.extend(range(int(a), int(b)))
    return episodes


def derived_episodes(root: Path) -> set[int]:
    """Episodes that no simulator run produced (deform-augment's moved copies: 0 simulated grips in
    meta/deform_sim.json's ``collected.grips``)."""
    path = Path(root) / DATASET_SIM_FILE
    if not path.is_file():
        return set()
    grips = (json.loads(path.read_text()).get("collected") or {}).get("grips") or {}
    return {int(ep) for ep, n in grips.items() if int(n) == 0}


def grip_windows(root: str | Path, episodes: list[int] | None, horizon: int,
                 copies: bool = False) -> list[list[list[float]]]:
    """Every run of `horizon` consecutive grips in the episodes (None: the ``train`` split, or all
    episodes if the dataset has no splits) of a grip-level dataset, whose last frame of each
    episode repeats its last grip (deform-export's contract) -> (P, horizon, A) nested lists.
    Derived copies (deform-augment) are left out unless `copies`: a turned copy's grips propose
    the turned shape, and scoring them all (8x) planned no closer (policy README, session 10)."""
    import pandas as pd

    root = Path(root)
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root / 'data'}: no parquet files (policy.cem_prior reads the training grips)")
    if episodes is None:
        info = json.loads((root / "meta" / "info.json").read_text())
        episodes = split_episodes(root, "train") if "train" in (info.get("splits") or {}) else None
    df = pd.concat([pd.read_parquet(f, columns=["episode_index", "frame_index", "action"]) for f in files])
    derived = set() if copies else derived_episodes(root)
    if derived:
        episodes = [e for e in (episodes if episodes is not None else df["episode_index"].unique()) if e not in derived]
    if episodes is not None:
        df = df[df["episode_index"].isin(list(episodes))]
    windows = []
    for _, ep in df.sort_values(["episode_index", "frame_index"]).groupby("episode_index"):
        grips = np.stack(ep["action"].to_numpy())[:-1]  # the last frame repeats the last grip
        windows += [grips[k:k + horizon].tolist() for k in range(len(grips) - horizon + 1)]
    if not windows:
        raise ValueError(f"{root}: no episode has {horizon} grips, so policy.cem_prior has nothing to propose "
                         f"(set policy.cem_prior=false or policy.horizon lower)")
    return windows
