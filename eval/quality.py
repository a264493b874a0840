"""Planning quality over goal suites and training seeds, paired per goal against no-op and the oracle.

    python -m eval.quality outputs/eval_ih/results.json outputs/eval_ood/results.json [more results.json ...]

Results files are grouped by goal set (the goal seeds identify it: a model-only run and a
baselines run on the same goals pair up). Checkpoints of one configuration trained with several
seeds are named `deform_wm[<encoder>]@<run>_s<seed>` (or `..._seed<seed>`); the seed suffix is
stripped to group them. For each suite and configuration:
- `CD`: mean over goals of the mean-L2 Chamfer distance (m), mean ± std over seeds;
- `/ noop`: mean over goals of the model's CD / mean over the same goals of no-op's, per seed,
  then mean ± std over seeds (the issue's headline ratio);
- `paired diff`: per goal, model - no-op (averaged over seeds), mean ± standard error over goals,
  and on how many goals the model is closer than no-op: a paired comparison has far less noise;
- `/ oracle`: the same ratio against the physics oracle on the goals it was run on (a `oracle`
  method in any results file), else `-`;
- `paired diff vs <first>`: per goal, this configuration - the first one listed (each averaged over
  seeds), mean ± standard error over goals: how a change is judged.
"""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from eval.goals import SUITE_NAMES, goal_suite

METRIC = "chamfer_l2"
_SEED = re.compile(r"_s(eed)?\d+$")


def config_name(method: str) -> str:
    return _SEED.sub("", method)


def suite_name(results: dict) -> str:
    gs = results["goal_set"]
    return gs.get("suite") or f"{gs['min_grips']}-{gs['max_grips']} grips"


def collect_by_suite(all_results: list[dict]) -> dict[str, dict]:
    """{suite: {"seeds": goal seeds, "methods": {name: {goal_seed: cd}}}}, merged over files."""
    suites: dict[str, dict] = {}
    for res in all_results:
        name = suite_name(res)
        entry = suites.setdefault(name, {"seeds": set(), "methods": {}})
        entry["seeds"] |= set(res["goal_set"]["seeds"])
        for method, m in res["methods"].items():
            entry["methods"].setdefault(method, {}).update({g["seed"]: g[METRIC] for g in m["per_goal"]})
    return suites


def _fmt(vals, digits=3) -> str:
    vals = np.asarray(vals, float)
    return f"{vals.mean():.{digits}f} ± {vals.std():.{digits}f}" if len(vals) > 1 else f"{vals.mean():.{digits}f}"


def quality_rows(suite: dict) -> list[dict]:
    methods = suite["methods"]
    if "noop" not in methods:
        return []  # quality_table says why
    noop, oracle = methods["noop"], methods.get("oracle", {})
    groups = defaultdict(list)
    for name in methods:
        if name.startswith("deform_wm"):
            groups[config_name(name)].append(name)
    rows = []
    for cfg, runs in groups.items():
        goals = sorted(set.intersection(*(set(methods[r]) for r in runs)) & set(noop))
        per_seed = np.array([[methods[r][g] for g in goals] for r in runs])  # (seeds, goals)
        noop_cd = np.array([noop[g] for g in goals])
        diff = per_seed.mean(0) - noop_cd
        row = {"config": cfg, "seeds": len(runs), "goals": len(goals),
               "cd": per_seed.mean(1), "ratio_noop": per_seed.mean(1) / noop_cd.mean(),
               "diff_mean": diff.mean(), "diff_sem": diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else 0.0,
               "closer": int((diff < 0).sum())}
        og = [g for g in goals if g in oracle]
        if og:
            idx = [goals.index(g) for g in og]
            row["ratio_oracle"] = per_seed[:, idx].mean(1) / np.mean([oracle[g] for g in og])
            row["oracle_goals"] = len(og)
        row["per_goal"] = dict(zip(goals, per_seed.mean(0), strict=True))
        rows.append(row)
    ref = rows[0]["per_goal"] if rows else {}
    for row in rows[1:]:  # each configuration against the first one, paired on the goals both have
        common = sorted(set(ref) & set(row["per_goal"]))
        d = np.array([row["per_goal"][g] - ref[g] for g in common])
        row["vs_first"] = (d.mean(), d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0, int((d < 0).sum()), len(d))
    return rows


def quality_table(all_results: list[dict]) -> str:
    out = []
    for name, suite in collect_by_suite(all_results).items():
        m = suite["methods"]
        out.append(f"### suite {name} ({len(suite['seeds'])} goals)\n")
        if "noop" not in m:
            out.append("no noop results for these goals: the ratios need deform-eval --baselines=true on them\n")
            continue
        rows = quality_rows(suite)
        out.append("| configuration | seeds | CD mean-L2 (m) | / noop | paired diff vs noop (m) | closer | / oracle "
                   f"| paired diff vs {rows[0]['config'] if rows else '-'} (m) |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in rows:
            orc = f"{_fmt(r['ratio_oracle'])} ({r['oracle_goals']} goals)" if "ratio_oracle" in r else "-"
            vs = "-" if "vs_first" not in r else (f"{r['vs_first'][0]:+.4f} ± {r['vs_first'][1]:.4f} "
                                                  f"(closer on {r['vs_first'][2]}/{r['vs_first'][3]})")
            out.append(f"| {r['config']} | {r['seeds']} | {_fmt(r['cd'], 4)} | {_fmt(r['ratio_noop'])} | "
                       f"{r['diff_mean']:+.4f} ± {r['diff_sem']:.4f} | {r['closer']}/{r['goals']} | {orc} | {vs} |")
        for base in ("noop", "random", "oracle", "replay"):
            if base in m:
                vals = list(m[base].values())
                out.append(f"| {base} | - | {np.mean(vals):.4f} ({len(vals)} goals) | "
                           f"{np.mean(vals) / np.mean([m['noop'][g] for g in m[base]]):.3f} | | | | |")
        out.append("")
    return "\n".join(out)


def from_oracle_bound(data: dict) -> list[dict]:
    """benchmarks/oracle_bound.py's JSON -> results-like dicts (one per goal set) with an oracle method."""
    out = []
    for folder, rows in data.items():
        if not isinstance(rows, dict) or folder in ("budget",):
            continue
        meta = json.loads((Path(folder) / "goals.json").read_text())
        per_goal = [{"seed": r["seed"], METRIC: r["oracle_chamfer_l2"]} for r in rows.values()]
        out.append({"goal_set": {"seeds": [r["seed"] for r in rows.values()], "min_grips": meta["min_grips"],
                                 "max_grips": meta["max_grips"], "suite": suite_of(meta)},
                    "methods": {"oracle": {"per_goal": per_goal}}})
    return out


def suite_of(goal_set_meta: dict) -> str | None:
    """The suite a saved goal set was made as (goals.json keeps its seed base and grip counts, not
    the suite's name), so the oracle's rows join deform-eval's results of the same suite."""
    for name in SUITE_NAMES:
        s = goal_suite(name, horizon=goal_set_meta["max_grips"])
        if (s.seed_base, s.min_grips, s.max_grips) == tuple(goal_set_meta[k] for k in ("seed_base", "min_grips", "max_grips")):
            return name
    return None


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        raise SystemExit("usage: python -m eval.quality RESULTS_JSON [RESULTS_JSON ...]")
    results = []
    for p in map(Path, argv):
        if not p.is_file():
            raise SystemExit(f"{p}: no such results.json (run deform-eval first)")
        data = json.loads(p.read_text())
        results += from_oracle_bound(data) if "budget" in data else [data]
    print(quality_table(results))


if __name__ == "__main__":
    main()
