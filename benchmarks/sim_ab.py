"""A simulator change against an earlier revision, interleaved in one process.

On these shared VMs one run of benchmarks/sim.py moves by +-20 % from the next, more than most
kernel changes gain. This loads deform_dataset/sim.py of a git revision next to the working
tree's, grips both the same way (default configuration, 1 thread unless --threads), then times
them in alternation: the stress kernel (10 calls), one env step and one rendered frame (the old
revision's render.py and today's, both drawing the working tree's particles, whose images must be
identical) per round. Each round gives a paired ratio new / old, so drifts of the machine cancel;
it prints min and median of each and the median and range of the paired ratios. The old
revision's sim.py runs with today's config.py and render.py, so it must not need fields they
have lost.

    .venv/bin/python benchmarks/sim_ab.py --old 1b29a7b [--rounds 15] [--threads 1]
"""

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def load_sim_module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.init_taichi = lambda *args: None  # Taichi is initialised once per process, by deform_dataset.sim
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="git revision whose deform_dataset/sim.py is the baseline")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    sources = {}
    for name in ("sim", "render"):
        show = subprocess.run(["git", "show", f"{args.old}:deform_dataset/{name}.py"], cwd=REPO,
                              capture_output=True, text=True)
        if show.returncode:
            sys.exit(f"sim_ab: git show {args.old}:deform_dataset/{name}.py failed: {show.stderr.strip()}")
        sources[name] = show.stdout

    import taichi as ti

    from deform_dataset.config import SimConfig
    from deform_dataset.sim import init_taichi

    init_taichi("cpu", args.threads)
    cfg = SimConfig(num_threads=args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in sources.items():
            (Path(tmp) / f"{name}_old.py").write_text(text)
        versions = {args.old: load_sim_module("sim_old", Path(tmp) / "sim_old.py"),
                    "working tree": load_sim_module("sim_new", REPO / "deform_dataset" / "sim.py")}
        renders = {args.old: load_sim_module("render_old", Path(tmp) / "render_old.py"),
                   "working tree": load_sim_module("render_new", REPO / "deform_dataset" / "render.py")}
        sims = {k: m.PlasticineSim(cfg) for k, m in versions.items()}
        for k, sim in sims.items():  # deformed, partly yielding material: the SVD's realistic case
            sim.grip(versions[k].GripAction(0.0, 0.0, 0.02, 0.3))
            sim.env_step()
        drawn = sims["working tree"]
        feet = drawn.finger_pos.to_numpy()[0].astype(np.float64) - drawn.offset
        renderers = {k: m.TopDownRenderer(drawn.renderer.cfg, cfg.cube_size, cfg.n_particles, drawn.finger_radius)
                     for k, m in renders.items()}
        images = {k: r.render(drawn.x, 0, drawn.offset, feet[:, :2]) for k, r in renderers.items()}
        same_images = np.array_equal(*images.values())
        times = {k: {"stress kernel": [], "env step": [], "render frame": []} for k in sims}
        for _ in range(args.rounds):
            for k, sim in sims.items():
                ti.sync()
                t = time.perf_counter()
                for _ in range(10):
                    sim.stress()
                ti.sync()
                times[k]["stress kernel"].append((time.perf_counter() - t) / 10 * 1e3)
                t = time.perf_counter()
                sim.env_step()
                ti.sync()
                times[k]["env step"].append((time.perf_counter() - t) * 1e3)
                t = time.perf_counter()
                renderers[k].render(drawn.x, 0, drawn.offset, feet[:, :2])
                times[k]["render frame"].append((time.perf_counter() - t) * 1e3)
    print(f"{cfg.n_particles:,} particles, {cfg.grid_size}^3 grid, {args.threads} thread(s), {args.rounds} rounds")
    print(f"rendered frames identical: {same_images} ({drawn.renderer.cfg.image_size}^2 pixels)")
    print(f"{'version':<16}{'what':<16}{'min ms':>10}{'median ms':>12}")
    for k, t in times.items():
        for what, v in t.items():
            print(f"{k:<16}{what:<16}{min(v):>10.2f}{statistics.median(v):>12.2f}")
    new, old = times["working tree"], times[args.old]
    for what in new:
        r = [a / b for a, b in zip(new[what], old[what])]
        print(f"paired working tree / {args.old}, {what}: median {statistics.median(r):.3f}x "
              f"(range {min(r):.3f}-{max(r):.3f})")


if __name__ == "__main__":
    main()
