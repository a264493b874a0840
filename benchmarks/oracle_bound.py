"""The physics oracle's figures on saved goal sets: CEM on the true simulator (eval/oracle.py).

    python benchmarks/oracle_bound.py GOALS_DIR [GOALS_DIR ...] --num 5 --samples 16 --iterations 5 \
        --out outputs/oracle.json

Per goal: the oracle's Chamfer distance (mean-L2, m), no-op's, the grips simulated, the wall
time, the budget and the machine (threads, scenes simulated at once); written after every goal
(a long run keeps what finished) and printed as a table. The goal sets carry their simulator
settings, so no dataset or checkpoint is needed.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from eval.goals import GoalSet
from eval.metrics import chamfer_both
from eval.oracle import OracleArgs, oracle_plan, oracle_sim
from eval.settings import load_settings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("goals", nargs="+")
    ap.add_argument("--num", type=int, default=5, help="first NUM goals of each set")
    ap.add_argument("--horizon", type=int, default=3)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--elites", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=16, help="candidates simulated at once")
    ap.add_argument("--out", default="outputs/oracle.json")
    a = ap.parse_args()
    args = OracleArgs(enabled=True, samples=a.samples, iterations=a.iterations, elites=a.elites, scenes=a.scenes)
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    machine = f"{platform.processor() or platform.machine()}, {a.threads} Taichi thread(s), {args.scenes} scenes"
    results["budget"] = {"samples": a.samples, "iterations": a.iterations, "elites": a.elites, "horizon": a.horizon}
    sim = None
    for folder in a.goals:
        gs = GoalSet.load(folder)
        if sim is None:
            st = load_settings(goal_set=gs, goals_where=folder, overrides={"sim": {"num_threads": a.threads}})
            sim = oracle_sim(st.sim, st.grip, st.render, args)
        rows = results.setdefault(str(folder), {})
        for g in gs.goals[: a.num]:
            if str(g.index) in rows:
                continue
            sim.reset()
            start = sim.snapshot()
            noop = chamfer_both(sim.particles(), g.particles)["chamfer_l2"]
            t0 = time.perf_counter()
            res = oracle_plan(sim, start, g.particles, a.horizon, args)
            rows[str(g.index)] = {"machine": machine, "budget": results["budget"], "seed": g.seed,
                                  "grips": len(g.actions), "oracle_chamfer_l2": res["cost"],
                                  "noop_chamfer_l2": noop, "actions": res["actions"].tolist(),
                                  "cem_costs": res["cem_costs"].tolist(), "grips_simulated": res["grips_simulated"],
                                  "wall_s": time.perf_counter() - t0}
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=1))
            print(f"{folder} goal {g.index}: oracle {res['cost']:.4f} noop {noop:.4f} "
                  f"({res['cost'] / noop:.2f}x) in {time.perf_counter() - t0:.0f} s", flush=True)
    for folder in a.goals:
        rows = results[str(folder)].values()
        o = sum(r["oracle_chamfer_l2"] for r in rows) / len(rows)
        n = sum(r["noop_chamfer_l2"] for r in rows) / len(rows)
        print(f"{folder}: {len(rows)} goals, oracle mean {o:.4f} m, noop {n:.4f} m, oracle / noop {o / n:.3f}")


if __name__ == "__main__":
    main()
