"""Timings of the evaluation's own work (no simulator): Chamfer, image MSE, the Rerun recording.

    .venv/bin/python benchmarks/eval_timings.py  (not eval.py: a script named eval.py would shadow the eval package)
"""

import tempfile
import time
from pathlib import Path

import numpy as np

from eval.metrics import chamfer_both, image_mse
from eval.rerun_log import RolloutRecorder


def best_of(fn, n=5) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    for n in (1_000, 10_000, 20_000):
        a, b = rng.random((n, 3)) * 0.2, rng.random((n, 3)) * 0.2
        print(f"chamfer (both forms, cKDTree) {n:>6} vs {n:>6} points: {best_of(lambda: chamfer_both(a, b)) * 1e3:7.1f} ms")
    img_a, img_b = (rng.random((2, 224, 224, 3)) * 255).astype(np.uint8)
    print(f"image_mse 224x224x3: {best_of(lambda: image_mse(img_a, img_b)) * 1e3:.2f} ms")

    yy, xx = np.mgrid[0:224, 0:224]
    img = np.stack([xx, yy, (xx + yy) // 2], -1).astype(np.uint8)
    cloud = rng.random((10_000, 3)).astype(np.float32) * 0.2
    methods, goals, grips = ["deform_wm[learned]", "deform_wm[dinov2]", "noop", "random", "replay"], 5, 3
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "rollouts.rrd"
        t = time.perf_counter()
        rec = RolloutRecorder(path, methods, goals, 10_000)
        for m in methods:
            for k in range(goals):
                root = rec.begin_rollout(m, k, img, cloud, img, cloud, {"chamfer_l2": 0.05})
                rec.log_plan(root, 1, np.linspace(2, 1, 20))
                for j in range(1, grips + 1):
                    rec.log_grip(root, j, img, cloud, (np.zeros((2, 3)), 0.015, 0.2), np.zeros(4),
                                 {"chamfer_l2": 0.05, "chamfer_sq": 0.001, "image_mse": 0.01})
                rec.end_rollout()
        rec.close()
        dt = time.perf_counter() - t
        print(f"rerun recording, {len(methods)} methods x {goals} goals x {grips} grips (10k particles, 2k logged): "
              f"{dt:.2f} s, {path.stat().st_size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
