"""Aggregate a deform-eval results.json over training seeds.

    python -m eval.seeds outputs/reproduce/eval/results.json

Checkpoints named `deform_wm[<encoder>]@<run>` (one per training seed) are grouped by encoder:
for each metric, the mean over seeds of the per-seed mean over goals, ± the std over seeds.
Baselines are shown as they are. The last lines check the quality bar of issue 4 section 9,
the learned model's mean Chamfer distance at most half of random's (and below no-op), in both
forms: the issue does not say which, and they disagree (squaring weighs large misses more).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from eval.metrics import SHAPE_METRICS


def group_by_encoder(results: dict) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for name, m in results["methods"].items():
        groups[name.split("@", 1)[0]].append(m)
    return groups


def seeds_table(results: dict) -> str:
    lines = ["| Method | runs | CD squared (m²) | CD mean-L2 (m) | Image MSE |", "|---|---|---|---|---|"]
    summary = {}
    for group, runs in group_by_encoder(results).items():
        cells = []
        for key in SHAPE_METRICS:
            vals = np.array([r["mean"][key] for r in runs], float)
            summary.setdefault(group, {})[key] = float(vals.mean())
            cells.append(f"{vals.mean():.4g} ± {vals.std():.2g}" if len(vals) > 1 else f"{vals.mean():.4g}")
        lines.append(f"| {group} | {len(runs)} | " + " | ".join(cells) + " |")
    out = "\n".join(lines)
    learned, rnd, noop = summary.get("deform_wm[learned]"), summary.get("random"), summary.get("noop")
    if learned and rnd:
        out += "\n"
        for key, form in (("chamfer_l2", "mean-L2"), ("chamfer_sq", "squared, the paper's form")):
            ratio = learned[key] / rnd[key]
            out += (f"\nlearned / random mean CD ({form}): {ratio:.3f} "
                    f"({'meets' if ratio <= 0.5 else 'misses'} the bar of <= 0.5)")
            if noop:
                out += f"; learned / noop: {learned[key] / noop[key]:.3f}"
    return out + "\n"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit("usage: python -m eval.seeds RESULTS_JSON")
    path = Path(argv[0])
    if not path.is_file():
        raise SystemExit(f"{path}: no such results.json (run deform-eval first)")
    print(seeds_table(json.loads(path.read_text())), end="")


if __name__ == "__main__":
    main()
