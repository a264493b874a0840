"""deform-export throughput by executor on this machine, in one run: episodes per minute for the
local executor with 1 and 2 workers and for Ray with 2 CPUs (2 tasks of 1 CPU), and Ray's
overhead per episode against local with 2 workers (the same 2 x 1-thread layout). Each figure
is a whole export (simulate + write both datasets) in a fresh process, after a warm-up export
that fills Taichi's kernel cache for both thread counts; Ray's start-up is printed on its own.
The machine must be otherwise idle for the figures to mean anything.

    .venv/bin/python benchmarks/scale.py                     # default simulator, 8 episodes
    .venv/bin/python benchmarks/scale.py --episodes 2 --n_particles 500 --grid_size 32 --grips 1
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RUNS = {"local_1_worker": dict(executor="local", workers=1),
        "local_2_workers": dict(executor="local", workers=2),
        "ray_2_cpus": dict(executor="ray", workers=1)}


def export_config(args, root: Path, **overrides):
    from deform_dataset.config import SimConfig
    from deform_dataset.export import ExportConfig

    return ExportConfig(root=root, repo_id="local/bench", episodes=args.episodes, val_episodes=0, grips=args.grips,
                        sim=SimConfig(n_particles=args.n_particles, grid_size=args.grid_size), **overrides)


def one(args) -> dict:
    """One measurement (this process only): a whole export with the named executor."""
    from deform_dataset.export import export

    cfg = export_config(args, Path(args.root), **RUNS[args.one])
    out = {"run": args.one}
    if cfg.executor == "ray":
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # a local instance on 127.0.0.1
        import ray

        t = time.perf_counter()
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        out["ray_init_s"] = time.perf_counter() - t
    t = time.perf_counter()
    export(cfg)
    out["export_s"] = time.perf_counter() - t
    return out


def run_child(args, name: str, root: Path) -> dict:
    cmd = [sys.executable, __file__, "--one", name, "--root", str(root), "--episodes", str(args.episodes),
           "--grips", str(args.grips), "--n_particles", str(args.n_particles), "--grid_size", str(args.grid_size)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if proc.returncode:
        raise SystemExit(f"{name} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8, help="episodes per measured export")
    p.add_argument("--grips", type=int, default=3)
    p.add_argument("--n_particles", type=int, default=10_000)
    p.add_argument("--grid_size", type=int, default=64)
    p.add_argument("--one", choices=sorted(RUNS), help=argparse.SUPPRESS)  # internal: one measurement
    p.add_argument("--root", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print(json.dumps(one(args)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        warm = argparse.Namespace(**{**vars(args), "episodes": 2})
        for name in ("local_1_worker", "local_2_workers"):  # Taichi's kernel cache, default and 1 thread
            run_child(warm, name, Path(tmp) / f"warm_{name}")
        results = {name: run_child(args, name, Path(tmp) / name) for name in RUNS}
    for r in results.values():
        r["episodes_per_min"] = 60 * args.episodes / r["export_s"]
    local2, ray = results["local_2_workers"], results["ray_2_cpus"]
    per_episode_local = local2["export_s"] / args.episodes
    overhead = (ray["export_s"] - local2["export_s"]) / args.episodes
    print(f"deform-export, {args.episodes} episodes x {args.grips} grips, {args.n_particles} particles, "
          f"{args.grid_size}^3 grid")
    for name, r in results.items():
        print(f"  {name:16s} {r['episodes_per_min']:7.2f} episodes/min  ({r['export_s']:.1f} s)")
    print(f"  Ray start-up (ray.init, not in the figures above): {ray['ray_init_s']:.1f} s")
    print(f"  Ray overhead per episode vs local 2 workers: {overhead:+.2f} s "
          f"({100 * overhead / per_episode_local:+.1f}% of {per_episode_local:.1f} s)")
    print(json.dumps({"episodes": args.episodes, "results": results, "ray_overhead_s_per_episode": overhead,
                      "ray_overhead_pct": 100 * overhead / per_episode_local}))


if __name__ == "__main__":
    main()
