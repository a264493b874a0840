"""How precise must a plan be? Execute each goal's own grips with Gaussian noise of a fraction of
each action's half-range (the search box of eval/oracle.py) and measure the Chamfer distance to
the goal relative to no-op. It calibrates every planning target: a ratio to no-op of r needs grips
about as precise as the noise level where this curve crosses r.

    python benchmarks/precision_curve.py outputs/eval/goals_in_horizon --num 5 --levels 0 0.025 0.05 0.1 0.15 0.3

Prints one row per level: mean CD (mean-L2, m), mean CD / mean no-op CD, over goals x draws, and
the spread over goals of each goal's mean ratio. Executions with the same number of grips run
`--scenes` at a time in one batched simulator (bit-identical to one at a time).
"""

from __future__ import annotations

import argparse

import numpy as np

from deform_dataset.sim import PlasticineSim
from eval.goals import GoalSet
from eval.metrics import chamfer_both
from eval.oracle import execute_batched, search_box
from eval.rollout import clip_to_workspace
from eval.settings import load_settings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("goals")
    ap.add_argument("--num", type=int, default=5)
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.025, 0.05, 0.1, 0.15, 0.3])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=16, help="executions simulated at once")
    a = ap.parse_args()
    gs = GoalSet.load(a.goals)
    st = load_settings(goal_set=gs, goals_where=a.goals, overrides={"sim": {"num_threads": a.threads}})
    sim = PlasticineSim(st.sim, st.grip, st.render, scenes=min(a.scenes, a.num * a.draws))
    lo, hi = search_box(sim.grip_cfg)
    half = (hi - lo) / 2
    sim.reset()
    start = sim.snapshot()
    goals = gs.goals[: a.num]
    noops = {g.index: chamfer_both(sim.particles(), g.particles)["chamfer_l2"] for g in goals}
    noop = np.mean(list(noops.values()))
    print(f"{len(goals)} goals of {a.goals}, {a.draws} draw(s) per level; no-op mean CD {noop:.4f} m")
    print("| noise (fraction of half-range) | mean CD (m) | / noop | per-goal / noop, std over goals |\n|---|---|---|---|")
    for level in a.levels:
        runs = []  # (goal, noisy grips); the same draws as one at a time with these seeds
        for g in goals:
            for d in range(a.draws):
                rng = np.random.default_rng(1000 * g.seed + d)
                runs.append((g, [clip_to_workspace(act + rng.normal(0, level, 4) * half, sim.grip_cfg)
                                 for act in g.actions]))
        cds = {}
        for length in sorted({len(grips) for _, grips in runs}):  # a batch's scenes grip in lock step
            same = [r for r in runs if len(r[1]) == length]
            ends = execute_batched(sim, start, [grips for _, grips in same], f"noise {level}")
            for (g, _), end in zip(same, ends, strict=True):
                cds.setdefault(g.index, []).append(chamfer_both(end, g.particles)["chamfer_l2"])
        mean_cd = np.mean([cd for v in cds.values() for cd in v])
        per_goal = [np.mean(v) / noops[k] for k, v in cds.items()]
        print(f"| {level:.3f} | {mean_cd:.4f} | {mean_cd / noop:.3f} | {np.std(per_goal):.3f} |", flush=True)


if __name__ == "__main__":
    main()
