"""Simulator throughput on this machine. Prints, at the default configuration (10k particles,
64^3 grid): us per particle per substep at 1 and 2 threads for deform-wm's simulator and the
straightforward baseline (benchmarks/baseline_mpm.py) in the same run, seconds per grip,
render ms per frame, the scene axis (B independent scenes in one set of kernels, as the oracle
runs its candidates) per scene-particle at 10k and 3k particles, env steps on 2 threads with
Taichi's threads pinned one per CPU (sim.pin_threads=always) against unpinned (never; the default
auto pins a lone process), and the wall time of the full
default export (skip with --skip_export, --skip_scenes, --pin_rounds 0; --pinning: only that).
`--profile` prints instead each kernel's share of an env step and how busy the two threads keep
the CPU while it runs.

    .venv/bin/python benchmarks/sim.py [--skip_export] [--skip_scenes] [--repeats 3] [--pin_rounds 3] [--pinning] [--profile]
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def measure(threads: int, which: str, steps: int) -> dict:
    """One process per measurement: Taichi's thread count is fixed at ti.init."""
    import taichi as ti

    from deform_dataset.config import SimConfig
    from deform_dataset.render import downsample
    from deform_dataset.sim import PlasticineSim, init_taichi

    cfg = SimConfig(num_threads=threads)
    init_taichi("cpu", threads)
    out = {"threads": threads, "impl": which, "n_particles": cfg.n_particles, "grid": cfg.grid_size}
    if which == "baseline":
        sys.path.insert(0, str(REPO / "benchmarks"))
        from baseline_mpm import BaselineP2G

        sim = PlasticineSim(cfg)  # only for the same initial particles
        base = BaselineP2G(cfg, sim.initial_positions())
        base.substep()
        ti.sync()
        t = time.perf_counter()
        for _ in range(steps * cfg.substeps):
            base.substep()
        ti.sync()
        out["us_per_particle_substep"] = (time.perf_counter() - t) / (steps * cfg.substeps) / cfg.n_particles * 1e6
        return out
    sim = PlasticineSim(cfg)
    sim.env_step()
    t = time.perf_counter()
    for _ in range(steps):
        sim.env_step()
    ti.sync()
    out["us_per_particle_substep"] = (time.perf_counter() - t) / (steps * cfg.substeps) / cfg.n_particles * 1e6
    sim.reset()
    t = time.perf_counter()
    sim.grip([0.0, 0.0, 0.02, 0.3])
    out["s_per_grip"] = time.perf_counter() - t
    sim.render()
    t = time.perf_counter()
    for _ in range(20):
        downsample(sim.render(), 224)
    out["render_ms"] = (time.perf_counter() - t) / 20 * 1e3
    return out


def profile_kernels(threads: int, steps: int) -> dict:
    """Per kernel (and host-side step) of env_step after a grip: ms per env step and the process's CPU time / wall time
    while it runs (2.0: both threads busy throughout; 1.0: one). Each launch is timed alone
    (ti.sync around it), so the totals are a little above env_step's."""
    import taichi as ti

    from deform_dataset.config import SimConfig
    from deform_dataset.sim import PlasticineSim, init_taichi

    init_taichi("cpu", threads)
    cfg = SimConfig(num_threads=threads)
    sim = PlasticineSim(cfg)
    sim.grip([0.0, 0.0, 0.02, 0.3])  # compiles, and deforms the material
    wall, cpu = {}, {}

    def timed(name, kernel):
        def run(*args):
            ti.sync()
            w, c = time.perf_counter(), time.process_time()
            out = kernel(*args)
            ti.sync()
            wall[name] = wall.get(name, 0.0) + time.perf_counter() - w
            cpu[name] = cpu.get(name, 0.0) + time.process_time() - c
            return out
        return run

    # env_step itself, each launch timed alone; active_box (bounds kernel + NaN / escape check) and
    # sort_particles (numpy sort + upload) are its host-side work
    for name in ("active_box", "sort_particles", "stress", "p2g", "grid_update", "g2p"):
        setattr(sim, name, timed(name, getattr(sim, name)))
    for _ in range(steps):
        sim.env_step()
    return {"threads": threads, "p2g_blocks": sim.cfg.p2g_blocks,
            "ms_per_env_step": {k: v / steps * 1e3 for k, v in wall.items()},
            "cpu_per_wall": {k: cpu[k] / v for k, v in wall.items()}, "launch_length": launch_length(),
            "few_iterations": few_heavy_iterations()}


def cpu_per_wall(kernel, n: int, reps: int) -> tuple[float, float]:
    """Wall seconds per launch of kernel(n) after a warm-up, and the process's CPU time / wall."""
    import taichi as ti

    kernel(n)
    ti.sync()
    w, c = time.perf_counter(), time.process_time()
    for _ in range(reps):
        kernel(n)
    ti.sync()
    wall = time.perf_counter() - w
    return wall / reps, (time.process_time() - c) / wall


def launch_length() -> dict:
    """CPU time / wall of one pure-compute kernel (10k independent iterations, no memory traffic)
    by its length: how long a launch must run before Taichi's second worker thread joins it."""
    import taichi as ti  # imported lazily, as everywhere here, so that the parent process never loads Taichi

    from deform_dataset.sim import spin_kernel

    out = ti.ndarray(ti.f32, 10_000)
    res = {}
    for n in (2, 20, 200, 2000):
        wall, ratio = cpu_per_wall(lambda n: spin_kernel(out, n), n, max(3, 2000 // n))
        res[f"{wall * 1e3:.2f} ms"] = ratio
    return res


def few_heavy_iterations() -> dict:
    """CPU time / wall of 8 heavy loop iterations (~1 ms each), as a plain range-for and spread over
    8 x CPU_CHUNK iterations with the work on the first of each: Taichi's CPU backend hands out at
    least 512 iterations at a time, so the plain loop runs on one thread (why p2g spreads its blocks)."""
    import taichi as ti

    from deform_dataset.sim import CPU_CHUNK, spin_value

    out = ti.field(ti.f32, 8)

    @ti.kernel
    def plain(n: ti.i32):
        for t in range(8):
            out[t] = spin_value(t, n)

    @ti.kernel
    def spread(n: ti.i32):
        for t, first in ti.ndrange(8, CPU_CHUNK):
            if first == 0:
                out[t] = spin_value(t, n)

    return {name: cpu_per_wall(kernel, 100_000, 5)[1] for name, kernel in (("plain range(8)", plain),
                                                                            ("8 x CPU_CHUNK", spread))}


def measure_scenes(threads: int, n: int, grid: int, scenes: int, steps: int) -> dict:
    """us per scene-particle per substep, B scenes gripped at once (different random grips)."""
    import numpy as np
    import taichi as ti

    from deform_dataset.config import SimConfig
    from deform_dataset.sim import PlasticineSim, init_taichi

    init_taichi("cpu", threads)
    cfg = SimConfig(n_particles=n, grid_size=grid, num_threads=threads)
    sim = PlasticineSim(cfg, scenes=scenes)
    rng = np.random.default_rng(0)
    g = sim.grip_cfg
    actions = np.column_stack([rng.uniform(*g.x_range, scenes) * 0.5, rng.uniform(*g.y_range, scenes) * 0.5,
                               rng.uniform(*g.sample_z_range, scenes), rng.uniform(*g.r_range, scenes)])
    sim.grip_all(actions)  # compiles, and deforms the material so that the timing is of a real grip
    ti.sync()
    t = time.perf_counter()
    for _ in range(steps):
        sim.env_step()
    ti.sync()
    us = (time.perf_counter() - t) / (steps * cfg.substeps) / (n * scenes) * 1e6
    return {"threads": threads, "n_particles": n, "grid": grid, "scenes": scenes, "us_per_scene_particle_substep": us}


def measure_pinning(threads: int, pin: bool, steps: int) -> dict:
    """ms per env step after a grip, `steps` of them, with Taichi's threads pinned one per CPU or not."""
    import taichi as ti

    from deform_dataset.config import SimConfig
    from deform_dataset.sim import PINNED_THREADS, PlasticineSim, thread_runtimes

    mode = "always" if pin else "never"
    sim = PlasticineSim(SimConfig(num_threads=threads, pin_threads=mode))
    sim.grip([0.0, 0.0, 0.02, 0.3])
    ms, before, start = [], thread_runtimes(), time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        sim.env_step()
        ti.sync()
        ms.append((time.perf_counter() - t) * 1e3)
    wall, ran = time.perf_counter() - start, thread_runtimes()
    busy = sorted(((ns - before.get(t, 0)) / 1e9 / wall for t, ns in ran.items() if t != os.getpid()), reverse=True)
    return {"threads": threads, "pinned": sorted(PINNED_THREADS.values()), "ms": ms, "busy": busy[:threads]}


def pinning_table(rounds: int, steps: int) -> None:
    """Separate processes alternated (pinning is fixed at ti.init, and an unpinned process keeps its
    placement for seconds at a time, so alternating within one process would not show it). The
    workers' busy shares tell the two causes of a slow process apart: ~0.5 each is two workers on
    one CPU; ~0.8 each with slow steps is a host that gives the vCPUs less."""
    import statistics

    med = {}
    print(f"\n2 threads, Taichi's threads pinned one per CPU or not: ms per env step after a grip, "
          f"median of {steps} per process, {rounds} processes each, alternated")
    for rep in range(rounds):
        for pin in (True, False):
            r = run_child(2, f"pin:{int(pin)}", steps)
            med.setdefault(pin, []).append(statistics.median(r["ms"]))
            print(f"  {'pinned to CPUs ' + str(r['pinned']) if pin else 'unpinned':<24}"
                  f"median {med[pin][-1]:6.1f}  min {min(r['ms']):6.1f}  max {max(r['ms']):6.1f}   "
                  f"workers busy {' / '.join(f'{b:.2f}' for b in r['busy'])} of the wall time")
    ratios = [a / b for a, b in zip(med[True], med[False])]
    print(f"pinned / unpinned: median of the process medians {statistics.median(med[True]) / statistics.median(med[False]):.2f}x, "
          f"paired per round {min(ratios):.2f}-{max(ratios):.2f}x")


def run_child(threads: int, which: str, steps: int) -> dict:
    res = subprocess.run([sys.executable, __file__, "--child", which, str(threads), str(steps)], cwd=REPO,
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip_export", action="store_true")
    ap.add_argument("--skip_scenes", action="store_true")
    ap.add_argument("--steps", type=int, default=10, help="env steps (x20 substeps) per timing")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--profile", action="store_true", help="only the per-kernel times and CPU use at 1 and 2 "
                    "threads (one scene, after a grip), --repeats times")
    ap.add_argument("--pin_rounds", type=int, default=3, help="processes each, pinned and unpinned (0: skip)")
    ap.add_argument("--pinning", action="store_true", help="only the pinned vs unpinned table")
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        which, threads, steps = args.child
        if which == "profile":
            print(json.dumps(profile_kernels(int(threads), int(steps))))
        elif which.startswith("pin:"):
            print(json.dumps(measure_pinning(int(threads), which == "pin:1", int(steps))))
        elif which.startswith("scenes:"):  # scenes:N:GRID:B
            n, grid, scenes = map(int, which.split(":")[1:])
            print(json.dumps(measure_scenes(int(threads), n, grid, scenes, int(steps))))
        else:
            print(json.dumps(measure(int(threads), which, int(steps))))
        return
    print(f"machine: {os.cpu_count()} cores; default config: 10,000 particles, 64^3 grid, 20 substeps/step")
    if args.profile:
        print(f"\n{'kernel':<16}{'threads':>8}{'ms per env step':>18}{'CPU time / wall':>18}")
        for rep in range(args.repeats):
            for threads in (1, 2):
                r = run_child(threads, "profile", args.steps)
                for k, ms in r["ms_per_env_step"].items():
                    print(f"{k:<16}{threads:>8}{ms:>18.1f}{r['cpu_per_wall'][k]:>18.2f}")
                print(f"{'total':<16}{threads:>8}{sum(r['ms_per_env_step'].values()):>18.1f}"
                      f"    p2g blocks {r['p2g_blocks']}")
                print(f"  a pure-compute kernel, CPU time / wall by launch length: "
                      + ", ".join(f"{k} {v:.2f}" for k, v in r["launch_length"].items()))
                print(f"  8 heavy loop iterations, CPU time / wall: "
                      + ", ".join(f"{k} {v:.2f}" for k, v in r["few_iterations"].items()))
        return
    if args.pinning:
        pinning_table(args.pin_rounds, 3 * args.steps)
        return
    rows = {}
    for rep in range(args.repeats):  # interleaved, so load changes hit both implementations alike
        for threads in (1, 2):
            for which in ("baseline", "deform_wm"):
                r = run_child(threads, which, args.steps)
                rows.setdefault((which, threads), []).append(r)
    print(f"\n{'implementation':<44}{'threads':>8}{'us/particle/substep (best)':>30}")
    for (which, threads), rs in rows.items():
        best = min(r["us_per_particle_substep"] for r in rs)
        name = "baseline (atomics, ti.svd, full grid)" if which == "baseline" else "deform_wm (p2g blocks, warm SVD)"
        print(f"{name:<44}{threads:>8}{best:>30.3f}")
    best = {k: min(r["us_per_particle_substep"] for r in rs) for k, rs in rows.items()}
    print(f"deform_wm / baseline, 1 thread: {best[('deform_wm', 1)] / best[('baseline', 1)]:.2f}x; "
          f"2 threads vs 1: deform_wm {best[('deform_wm', 1)] / best[('deform_wm', 2)]:.2f}x, "
          f"baseline {best[('baseline', 1)] / best[('baseline', 2)]:.2f}x")
    ours = rows[("deform_wm", 1)]
    print(f"\nseconds per simulated grip (40 env steps, 1 thread): {min(r['s_per_grip'] for r in ours):.2f}")
    print(f"render 512^2 + downsample to 224 (1 thread): {min(r['render_ms'] for r in ours):.1f} ms per frame")
    if not args.skip_scenes:
        scene_rows = {}
        for rep in range(args.repeats):
            for n, grid, many in ((10000, 64, 4), (3000, 48, 16)):
                for threads in (1, 2):
                    for scenes in (1, many):
                        r = run_child(threads, f"scenes:{n}:{grid}:{scenes}", max(2, args.steps // 2))
                        scene_rows.setdefault((n, grid, threads, scenes), []).append(r["us_per_scene_particle_substep"])
        print(f"\n{'scene axis':<28}{'threads':>8}{'scenes':>8}{'us/scene-particle/substep (best)':>36}")
        for (n, grid, threads, scenes), us in scene_rows.items():
            print(f"{f'{n} particles, {grid}^3 grid':<28}{threads:>8}{scenes:>8}{min(us):>36.3f}")
        for n, grid, many in ((10000, 64, 4), (3000, 48, 16)):
            b = {k[2:]: min(v) for k, v in scene_rows.items() if k[:2] == (n, grid)}
            print(f"{n} particles: {many} scenes vs 1, 1 thread {b[(1, 1)] / b[(1, many)]:.2f}x, "
                  f"2 threads {b[(2, 1)] / b[(2, many)]:.2f}x; 2 threads vs 1 at {many} scenes "
                  f"{b[(1, many)] / b[(2, many)]:.2f}x, at 1 scene {b[(1, 1)] / b[(2, 1)]:.2f}x")
    if args.pin_rounds:
        pinning_table(args.pin_rounds, 3 * args.steps)
    if not args.skip_export:
        out = Path(tempfile.mkdtemp()) / "bench_export"
        t = time.time()
        done = subprocess.run([str(Path(sys.executable).with_name("deform-export")), f"--root={out}", "--workers=2"],
                              check=True, env={**os.environ, "HF_HUB_OFFLINE": "1", "SVT_LOG": "1"},
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        print(f"full default export (60 episodes x 3 grips, both datasets, videos, particles, --workers=2): "
              f"{time.time() - t:.0f} s")
        print("  " + next(line.strip() for line in done.stdout.splitlines() if line.strip().startswith("simulate ")))
        shutil.rmtree(out.parent)


if __name__ == "__main__":
    main()
