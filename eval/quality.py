"""Planning quality over goal suites and training seeds, paired per goal against no-op and the oracle.

    python -m eval.quality outputs/eval_ih/results.json outputs/eval_ood/results.json [more results.json ...]

Results files are grouped by goal set (the goal seeds identify it: a model-only run and a
baselines run on the same goals pair up). Checkpoints of one configuration trained with several
seeds are named `deform_wm[<encoder>]@<run>_s<seed>` (or `..._seed<seed>`); the seed suffix is
stripped to group them. A run planned with another planner seed (deform-eval --plan.seed=P, P != 0:
other CEM draws from the same checkpoint) is one more run of its configuration, named `... [plan seed P]`,
so the same label at several planner seeds needs no renaming; the `seeds` column then says training
seeds x planner seeds, and a line under the table gives `/ noop` per planner seed. CEM's draws move a
result by about as much as many levers (the planner-seed spread in policies/deform_wm/README.md),
and one planner seed shared by every training seed leaves that spread out of the ± std. For each
suite and configuration:
- `CD`: mean over goals of the mean-L2 Chamfer distance (m), mean ± std over runs (seeds);
- `/ noop`: mean over goals of the model's CD / mean over the same goals of no-op's, per seed,
  then mean ± std over seeds (the issue's headline ratio);
- `paired diff`: per goal, model - no-op (averaged over seeds), mean ± standard error over goals,
  and on how many goals the model is closer than no-op: a paired comparison has far less noise;
- `/ oracle[SxI]`: the same ratio against the physics oracle on the goals it was run on (deform-eval's
  `oracle` method or benchmarks/oracle_bound.py's JSON), one column per search: samples x iterations,
  `+prior` when it scored a dataset's windows first, and its cost when not the Chamfer distance
  (oracles that differ in these are never merged); `-` without one;
- `paired diff vs <first>`: per goal, this configuration - the first one listed (each averaged over
  seeds), mean ± standard error over goals: how a change is judged.

`--per_goal` adds a table per suite of every goal an oracle ran on (no-op's distance, each oracle and
each configuration over no-op); `--plot PNG` draws the oracles' best cost so far per CEM iteration
over no-op, one line per goal, with each configuration's distance on that goal at the right.
`--per_grip` adds a table per suite of each configuration's distance / no-op after each grip executed
(mean ± std over runs), `--per_grip_plot PNG` draws it: where an MPC episode gets close and where it drifts.
"""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from eval.goals import IGNORED_SIM_FIELDS, SUITE_NAMES, goal_suite

METRIC = "chamfer_l2"
_SEED = re.compile(r"_s(eed)?\d+$")
_PLAN_SEED = re.compile(r" \[plan seed (\d+)\]$")


def config_name(method: str) -> str:
    return _SEED.sub("", _PLAN_SEED.sub("", method))


def plan_seed_of(method: str) -> int:
    found = _PLAN_SEED.search(method)
    return int(found.group(1)) if found else 0


def suite_name(results: dict) -> str:
    gs = results["goal_set"]
    return gs.get("suite") or f"{gs['min_grips']}-{gs['max_grips']} grips"


def oracle_label(samples: int, iterations: int, prior=None, cost: str = METRIC, elites: int = 4, seed: int = 0,
                 keep_elites: int | None = None) -> str:
    """The name an oracle's search goes by in the tables: oracle[16x20], oracle[16x20+prior], and with
    settings other than the defaults their values: oracle[16x20 elites 8 seed 1]. The default keeps every
    elite (the planner's default); results that do not record keep_elites ran classic CEM (keep_elites 0)."""
    keep_elites = elites if keep_elites is None else keep_elites
    extra = "".join(f" {k} {v}" for k, v, default in (("elites", elites, 4), ("keep_elites", keep_elites, elites),
                                                       ("seed", seed, 0)) if v != default)
    return f"oracle[{samples}x{iterations}{'+prior' if prior else ''}{extra}{'' if cost == METRIC else ' ' + cost}]"


# What pairs results per goal: the same goal seeds in the same physics (the simulator and the grips; the
# camera changes the images, not the Chamfer distance; IGNORED_SIM_FIELDS change the time, or float order only).
PHYSICS_KEYS = ("sim", "grip")
_NOT_SETTINGS = {"mean", "std", "per_goal", "scenes"}  # numbers, and what changes the time, not the plan


def method_settings(results: dict, m: dict) -> dict:
    """What decides a method's results besides the goals: results.json's description of it, and for a
    planner the run's MPC flags and plan seed."""
    settings = {k: v for k, v in m.items() if k not in _NOT_SETTINGS}
    if m.get("kind") in ("policy", "joint"):
        settings |= {k: v for k, v in results.get("config", {}).items() if k in ("mpc", "mpc_history", "mpc_warm_start", "mpc_grips", "plan_seed")}
    return settings


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """'key: a vs b' for each key both hold with different values (nested dicts by dotted key); a key
    only one holds (a results.json from before it was recorded) is not a difference."""
    out = []
    for k in sorted(set(a) & set(b)):
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            out += differences(a[k], b[k], f"{prefix}{k}.")
        elif a[k] != b[k]:
            out.append(f"{prefix}{k}: {a[k]!r} vs {b[k]!r}")
    return out


def source(results: dict) -> str:
    return results.get("_source", "an in-memory results dict")


def collect_by_suite(all_results: list[dict]) -> dict[str, dict]:
    """{suite: {"seeds": goal seeds, "methods": {name: {goal_seed: cd}}, "traces": {oracle: {goal_seed:
    best cost so far (m): the prior's best (NaN without one), then after each iteration}}, "per_grip":
    {name: {goal_seed: cd before the first grip and after each}}}}, merged over files.

    Merging never mixes two things under one name: a suite's files must share the physics, a method
    name must mean the same settings in every file, and a goal measured twice must measure the same;
    otherwise a ValueError names both files and what differs."""
    suites: dict[str, dict] = {}
    physics_of: dict[str, tuple] = {}  # suite -> (physics, file)
    seen: dict[tuple, tuple] = {}  # (suite, method) -> (settings, file)
    origin: dict[tuple, str] = {}  # (suite, method, goal seed) -> file
    for res in all_results:
        name, src = suite_name(res), source(res)
        entry = suites.setdefault(name, {"seeds": set(), "methods": {}, "traces": {}, "per_grip": {}})
        entry["seeds"] |= set(res["goal_set"]["seeds"])
        physics = {k: {f: x for f, x in v.items() if f not in IGNORED_SIM_FIELDS}
                   for k, v in res.get("config", {}).items() if k in PHYSICS_KEYS}
        if physics:
            first = physics_of.setdefault(name, (physics, src))
            if diff := differences(first[0], physics):
                raise ValueError(f"suite {name}: {first[1]} and {src} ran the same goal seeds in different "
                                 f"physics ({'; '.join(diff[:4])}): their results do not pair per goal")
        for method, m in res["methods"].items():
            if m.get("kind") == "oracle":  # deform-eval's oracle: named by its search
                c = m["cem"]
                method = oracle_label(c["samples"], c["iterations"], m.get("prior"), METRIC, c.get("elites", 4),
                                      c.get("seed", 0), c.get("keep_elites", 0))
            settings = method_settings(res, m)
            if settings.get("plan_seed"):  # other CEM draws from the same checkpoint: another run
                method = f"{method} [plan seed {settings['plan_seed']}]"
            earlier = seen.setdefault((name, method), (settings, src))
            if diff := differences(earlier[0], settings):
                raise ValueError(f"suite {name}: {method!r} means other settings in {earlier[1]} than in {src} "
                                 f"({'; '.join(diff[:4])}): give one run --plan.label=NAME (deform-eval), or evaluate "
                                 "the checkpoints in one deform-eval, so that each name is one method")
            values = entry["methods"].setdefault(method, {})
            for g in m["per_goal"]:
                if g["seed"] in values and not np.isclose(values[g["seed"]], g[METRIC], rtol=1e-6, atol=0):
                    raise ValueError(f"suite {name}: {method!r} on goal seed {g['seed']}: {METRIC} "
                                     f"{values[g['seed']]:.6f} in {origin[name, method, g['seed']]} but "
                                     f"{g[METRIC]:.6f} in {src}, with the same settings: pass one of the two")
                values[g["seed"]] = g[METRIC]
                origin[name, method, g["seed"]] = src
                if f"{METRIC}_per_grip" in g:  # the distance before the first grip and after each one
                    entry["per_grip"].setdefault(method, {})[g["seed"]] = np.asarray(g[f"{METRIC}_per_grip"], float)
                if "cem_costs" in g:  # position 0: the prior's best (NaN without one), then iteration 1, 2 ...
                    start = np.nan if g.get("prior_cost") is None else g["prior_cost"]
                    entry["traces"].setdefault(method, {})[g["seed"]] = np.fmin.accumulate([start, *g["cem_costs"]])
    return suites


def oracles(methods: dict) -> list[str]:
    return sorted(m for m in methods if m.startswith("oracle["))


def config_runs(methods: dict) -> dict[str, list[str]]:
    """{configuration: its checkpoints' method names} (the seeds of one configuration together)."""
    groups = defaultdict(list)
    for name in methods:
        if name.startswith("deform_wm"):
            groups[config_name(name)].append(name)
    return groups


def _fmt(vals, digits=3) -> str:
    vals = np.asarray(vals, float)
    return f"{vals.mean():.{digits}f} ± {vals.std():.{digits}f}" if len(vals) > 1 else f"{vals.mean():.{digits}f}"


def quality_rows(suite: dict) -> list[dict]:
    methods = suite["methods"]
    if "noop" not in methods:
        return []  # quality_table says why
    noop = methods["noop"]
    rows = []
    for cfg, runs in config_runs(methods).items():
        goals = sorted(set.intersection(*(set(methods[r]) for r in runs)) & set(noop))
        per_seed = np.array([[methods[r][g] for g in goals] for r in runs])  # (seeds, goals)
        noop_cd = np.array([noop[g] for g in goals])
        diff = per_seed.mean(0) - noop_cd
        plan_seeds, trained = sorted({plan_seed_of(r) for r in runs}), len({_PLAN_SEED.sub("", r) for r in runs})
        seeds = f"{trained} x {len(plan_seeds)} planner" if len(runs) == trained * len(plan_seeds) else \
            f"{len(runs)} ({trained} trained, {len(plan_seeds)} planner)"  # not every pair was run
        row = {"config": cfg, "seeds": str(len(runs)) if len(plan_seeds) == 1 else seeds, "goals": len(goals),
               "cd": per_seed.mean(1), "ratio_noop": per_seed.mean(1) / noop_cd.mean(),
               "diff_mean": diff.mean(), "diff_sem": diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else 0.0,
               "closer": int((diff < 0).sum())}
        row["vs_oracle"] = {}  # {oracle: (per-seed ratio on the goals it ran on, how many)}
        for name in oracles(methods):
            og = [g for g in goals if g in methods[name]]
            if og:
                idx = [goals.index(g) for g in og]
                row["vs_oracle"][name] = (per_seed[:, idx].mean(1) / np.mean([methods[name][g] for g in og]), len(og))
        row["per_goal"] = dict(zip(goals, per_seed.mean(0), strict=True))
        if len(plan_seeds) > 1:  # {planner seed: the ratio of each of its runs}
            row["by_plan_seed"] = {p: row["ratio_noop"][[plan_seed_of(r) == p for r in runs]] for p in plan_seeds}
        rows.append(row)
    ref = rows[0]["per_goal"] if rows else {}
    for row in rows[1:]:  # each configuration against the first one, paired on the goals both have
        common = sorted(set(ref) & set(row["per_goal"]))
        d = np.array([row["per_goal"][g] - ref[g] for g in common])
        row["vs_first"] = (d.mean(), d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0, int((d < 0).sum()), len(d))
    return rows


def quality_table(suites: dict[str, dict]) -> str:
    """suites: collect_by_suite's."""
    out = []
    for name, suite in suites.items():
        m = suite["methods"]
        out.append(f"### suite {name} ({len(suite['seeds'])} goals)\n")
        if "noop" not in m:
            out.append("no noop results for these goals: the ratios need deform-eval --baselines=true on them\n")
            continue
        rows, orc_names = quality_rows(suite), oracles(m)
        orc_cols = [f"/ {o}" for o in orc_names] or ["/ oracle"]
        out.append("| configuration | seeds | CD mean-L2 (m) | / noop | paired diff vs noop (m) | closer | "
                   + " | ".join(orc_cols) + f" | paired diff vs {rows[0]['config'] if rows else '-'} (m) |")
        out.append("|---" * (7 + len(orc_cols)) + "|")
        for r in rows:
            orc = [f"{_fmt(r['vs_oracle'][o][0])} ({r['vs_oracle'][o][1]} goals)" if o in r["vs_oracle"] else "-"
                   for o in orc_names] or ["-"]
            vs = "-" if "vs_first" not in r else (f"{r['vs_first'][0]:+.4f} ± {r['vs_first'][1]:.4f} "
                                                  f"(closer on {r['vs_first'][2]}/{r['vs_first'][3]})")
            out.append(f"| {r['config']} | {r['seeds']} | {_fmt(r['cd'], 4)} | {_fmt(r['ratio_noop'])} | "
                       f"{r['diff_mean']:+.4f} ± {r['diff_sem']:.4f} | {r['closer']}/{r['goals']} | "
                       + " | ".join(orc) + f" | {vs} |")
        for base in ("noop", "random", "replay", *orc_names):
            if base in m:
                vals = list(m[base].values())
                out.append(f"| {base} | - | {np.mean(vals):.4f} ({len(vals)} goals) | "
                           f"{np.mean(vals) / np.mean([m['noop'][g] for g in m[base]]):.3f} |" + " |" * (3 + len(orc_cols)))
        for r in rows:
            if "by_plan_seed" in r:
                out.append(f"\n{r['config']}, / noop per planner seed: "
                           + "; ".join(f"{p}: {_fmt(v)} ({len(v)} run{'' if len(v) == 1 else 's'})" for p, v in r["by_plan_seed"].items()))
        out.append("")
    return "\n".join(out)


def per_goal_table(suites: dict[str, dict]) -> str:
    """Every goal an oracle ran on: no-op's distance, each oracle's and each configuration's over it."""
    out = []
    for name, suite in suites.items():
        m = suite["methods"]
        orc = oracles(m)
        goals = sorted({g for o in orc for g in m[o]} & set(m.get("noop", {})))
        if not goals:
            continue
        configs = config_runs(m)
        out.append(f"### suite {name}: per goal, / noop (configurations: mean over seeds)\n")
        out.append("| goal seed | noop (m) | " + " | ".join([*orc, *configs]) + " |")
        out.append("|---" * (2 + len(orc) + len(configs)) + "|")
        for g in goals:
            cells = [f"{m[o][g] / m['noop'][g]:.3f}" if g in m[o] else "-" for o in orc]
            for runs in configs.values():
                vals = [m[r][g] for r in runs if g in m[r]]
                cells.append(f"{np.mean(vals) / m['noop'][g]:.3f} ({len(vals)})" if vals else "-")
            out.append(f"| {g} | {m['noop'][g]:.4f} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def _figure(panels: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 4.5), squeeze=False, constrained_layout=True)
    return plt, fig, axes[0]


def _save(plt, fig, axes, path: Path) -> Path:
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def grip_curves(suite: dict) -> dict[str, np.ndarray]:
    """{configuration: (runs, grips + 1)}: per run, the mean distance over the goals after 0, 1, ... grips
    over no-op's mean on the same goals (1 at grip 0: every rollout starts from the cube no-op keeps). The
    goals are those no-op and every run of the configuration have; a configuration's runs execute as many
    grips (one method name is one set of settings, --mpc_grips included)."""
    noop, per_grip = suite["methods"].get("noop", {}), suite["per_grip"]
    curves = {}
    for cfg, runs in sorted(config_runs(suite["methods"]).items()):
        runs = [r for r in runs if r in per_grip]
        goals = sorted(set(noop).intersection(*(per_grip[r] for r in runs))) if runs else []
        if goals:
            ref = np.mean([noop[g] for g in goals])
            curves[cfg] = np.stack([np.mean([per_grip[r][g] for g in goals], axis=0) / ref for r in runs])
    return curves


def per_grip_table(grip_curves_by_suite: dict[str, dict[str, np.ndarray]]) -> str:
    """Per suite: each configuration's distance / no-op after each grip, mean ± std over runs."""
    out = []
    for name, curves in grip_curves_by_suite.items():
        width = max(c.shape[1] for c in curves.values())
        out += [f"### suite {name}: Chamfer / no-op after each grip", "",
                "| configuration | runs | " + " | ".join(f"grip {k}" for k in range(1, width)) + " |",
                "|---|---|" + "---|" * (width - 1)]
        for cfg, c in curves.items():
            cells = [_fmt(c[:, k]) if k < c.shape[1] else "-" for k in range(1, width)]
            out.append(f"| {cfg} | {len(c)} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def plot_grip_curves(grip_curves_by_suite: dict[str, dict[str, np.ndarray]], path: Path) -> Path | None:
    """grip_curves as lines, one panel per suite, ± std over runs as a band; no-op is the line at 1."""
    if not grip_curves_by_suite:
        return None
    plt, fig, axes = _figure(len(grip_curves_by_suite))
    for ax, (name, by_cfg) in zip(axes, grip_curves_by_suite.items(), strict=True):
        for cfg, c in by_cfg.items():
            x, mean, std = np.arange(c.shape[1]), c.mean(0), c.std(0)
            (line,) = ax.plot(x, mean, "o-", ms=3, label=f"{cfg} ({len(c)})")
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.15)
        ax.axhline(1.0, color="k", ls="--", lw=0.8, label="noop")
        ax.set(title=name, xlabel="grips executed", ylabel="Chamfer (mean-L2) / no-op")
    return _save(plt, fig, axes, path)


def plot_traces(suites: dict[str, dict], path: Path) -> Path | None:
    """Per suite: each oracle's best cost so far / noop per CEM iteration (0 = the prior's best, when it
    scored one), a line per goal; each configuration's mean distance / noop on that goal at the right."""
    suites = {n: s for n, s in suites.items() if s["traces"] and "noop" in s["methods"]}
    if not suites:
        return None
    plt, fig, axes = _figure(len(suites))
    for ax, (name, suite) in zip(axes, suites.items(), strict=True):
        m, colours = suite["methods"], plt.rcParams["axes.prop_cycle"].by_key()["color"]
        configs = sorted(config_runs(m).items())
        goals = sorted({g for t in suite["traces"].values() for g in t} & set(m["noop"]))
        end = max(len(t[g]) for t in suite["traces"].values() for g in t)
        for k, g in enumerate(goals):
            c = colours[k % len(colours)]
            for style, (o, traces) in zip(("-", "--", ":", "-."), sorted(suite["traces"].items())):
                if g in traces:
                    ax.plot(traces[g] / m["noop"][g], style, color=c, label=f"{o}" if k == 0 else None)
            for j, (cfg, runs) in enumerate(configs):
                vals = [m[r][g] for r in runs if g in m[r]]
                if vals:
                    ax.plot(end + 0.5 * j, np.mean(vals) / m["noop"][g], "os^vD"[j % 5], color=c,
                            label=cfg if k == 0 else None)
        ax.set(title=f"{name}: {len(goals)} goals", xlabel="CEM iteration (0: the prior's best; markers: models)",
               ylabel="Chamfer (mean-L2) / no-op")
    return _save(plt, fig, axes, path)


def from_oracle_bound(data: dict) -> list[dict]:
    """benchmarks/oracle_bound.py's JSON -> results-like dicts (one per goal set) with an oracle method."""
    out = []
    for folder, rows in data.items():
        if not isinstance(rows, dict) or folder in ("budget",):
            continue
        meta = json.loads((Path(folder) / "goals.json").read_text())
        per_goal = [{"seed": r["seed"], METRIC: r["oracle_chamfer_l2"]}
                    | {k: r[k] for k in ("cem_costs", "prior_cost") if k in r} for r in rows.values()]
        b = data["budget"]
        name = oracle_label(b["samples"], b["iterations"], b.get("prior"), data.get("cost", METRIC), b.get("elites", 4),
                            keep_elites=b.get("keep_elites", 0))
        out.append({"goal_set": {"seeds": [r["seed"] for r in rows.values()], "min_grips": meta["min_grips"],
                                 "max_grips": meta["max_grips"], "suite": suite_of(meta)},
                    "methods": {name: {"per_goal": per_goal}}})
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
    import argparse

    ap = argparse.ArgumentParser(prog="python -m eval.quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", metavar="RESULTS_JSON", help="deform-eval results.json or oracle_bound.py JSON")
    ap.add_argument("--per_goal", action="store_true", help="also a table per goal of every goal an oracle ran on")
    ap.add_argument("--plot", metavar="PNG", help="draw the oracles' best cost per CEM iteration beside the models'")
    ap.add_argument("--per_grip", action="store_true", help="also a table per suite of each configuration's "
                    "distance / no-op after each grip executed")
    ap.add_argument("--per_grip_plot", metavar="PNG", help="draw those per-grip curves")
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)
    results = []
    for p in map(Path, a.results):
        if not p.is_file():
            raise SystemExit(f"{p}: no such results.json (run deform-eval first)")
        data = json.loads(p.read_text())
        results += [r | {"_source": str(p)} for r in (from_oracle_bound(data) if "budget" in data else [data])]
    try:
        suites = collect_by_suite(results)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    print(quality_table(suites))
    if a.per_goal:
        print(per_goal_table(suites))
    # {suite: grip_curves} once for both flags, and only when asked: the plain table never needs them
    curves = {n: c for n, s in suites.items() if (c := grip_curves(s))} if a.per_grip or a.per_grip_plot else {}
    if a.per_grip:
        print(per_grip_table(curves))
    if a.per_grip_plot:
        done = plot_grip_curves(curves, Path(a.per_grip_plot))
        print(f"wrote {done}" if done else
              f"--per_grip_plot {a.per_grip_plot}: no per-grip distances with no-op on their goals")
    if a.plot:
        done = plot_traces(suites, Path(a.plot))
        print(f"wrote {done}" if done else f"--plot {a.plot}: no oracle with a per-iteration trace and no-op on its goals")


if __name__ == "__main__":
    main()
