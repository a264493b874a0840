"""deform-eval's simulation processes against its one-process path, in one run: a baselines-only
evaluation (goals made in the run, noop, random, replay) with `--workers=1` (everything in the
driver's simulator) and with `--workers=N`, alternated over rounds in fresh processes, each pair
on the same goals. Prints each run's wall time, the paired ratios, and whether results.json agreed
(it must: the simulator is bit-identical for any thread count). The machine must be otherwise idle.

    .venv/bin/python benchmarks/eval_workers.py                        # 12 goals at 3k particles, 2 rounds
    .venv/bin/python benchmarks/eval_workers.py --goals 3 --n_particles 10000 --grid_size 64
    .venv/bin/python benchmarks/eval_workers.py --policy_path outputs/demo/train --goals 3   # the demo's eval

Measured in session 58 (2-core AMD EPYC; README's Speed section): 12 goals at 3k 0.75-0.81x,
5 goals 0.83-0.98x, 3 goals 0.97-1.25x, hence deform-eval's default of two goals per process.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EVAL = Path(sys.executable).with_name("deform-eval")


def evaluate(args, out: Path, workers: int) -> tuple[float, dict]:
    cmd = [str(EVAL), f"--output_dir={out}", f"--goals.num={args.goals}", f"--random.draws={args.draws}",
           f"--workers={workers}", "--update_cards=false"]
    if args.policy_path:
        cmd.append(f"--policy.path={args.policy_path}")
    else:
        cmd += [f"--sim.n_particles={args.n_particles}", f"--sim.grid_size={args.grid_size}"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return time.perf_counter() - start, without_timings(json.loads((out / "results.json").read_text())["methods"])


def without_timings(x):
    if isinstance(x, dict):
        return {k: without_timings(v) for k, v in x.items() if k not in ("plan_time_s", "wall_time_s")}
    return [without_timings(v) for v in x] if isinstance(x, list) else x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--goals", type=int, default=12)
    ap.add_argument("--draws", type=int, default=2, help="random baseline draws per goal")
    ap.add_argument("--n_particles", type=int, default=3000)
    ap.add_argument("--grid_size", type=int, default=48)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--policy_path", default=None, help="a checkpoint: its simulator, and its plans as one more method")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.rounds):
            one, one_results = evaluate(args, Path(d) / f"r{r}_one", 1)
            many, many_results = evaluate(args, Path(d) / f"r{r}_many", args.workers)
            same = "identical" if many_results == one_results else "DIFFERENT"
            print(f"round {r + 1}: --workers=1 {one:.1f} s, --workers={args.workers} {many:.1f} s "
                  f"({many / one:.2f}x); results.json {same}", flush=True)


if __name__ == "__main__":
    main()
