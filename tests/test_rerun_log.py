"""The evaluation's Rerun recording, read back: entity paths, frames per timeline, the file
verifies, and the native viewer renders it headless."""

import glob
import os
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun_cli

from eval.rerun_log import RolloutRecorder, entity_name

RERUN_BIN = Path(rerun_cli.__file__).parent / "rerun"
METHODS = ["deform_wm[learned]", "noop"]
GRIPS = 3


def chunk_rows(path: Path) -> dict[str, dict[str, int]]:
    """entity path -> {timeline: rows}, static rows under '<static>'."""
    from rerun.experimental import RrdReader

    rows: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for chunk in RrdReader(path).stream():
        names = [t for t in chunk.timeline_names if t not in ("log_tick", "log_time")] or ["<static>"]
        for t in names:
            rows[str(chunk.entity_path)][t] += chunk.num_rows
    return rows


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "rollouts.rrd"
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:224, 0:224]
    rec = RolloutRecorder(path, METHODS, num_goals=2, n_particles=3000, max_points=500)
    for m in METHODS:
        for k in range(2):
            # Smooth, varied images (a real render has many colours; noise would compress badly).
            img = np.stack([(xx + 40 * k) % 256, yy, (xx + yy) // 2], -1).astype(np.uint8)
            cloud = rng.random((3000, 3)).astype(np.float32) * 0.2
            root = rec.begin_rollout(m, k, img, cloud, img, cloud, {"chamfer_l2": 0.05})
            rec.log_plan(root, 1, np.linspace(2.0, 1.0, 5))
            for j in range(1, GRIPS + 1):
                fingers = (np.array([[-0.05, 0, 0.1], [0.05, 0, 0.1]], np.float32), 0.015, 0.2)
                rec.log_grip(root, j, img, cloud + 0.001 * j, fingers, np.array([0.0, 0.01, 0.03, 0.5]),
                             {"chamfer_l2": 0.05 / j, "chamfer_sq": 0.001 / j})
            rec.end_rollout()
    rec.close()
    return path


def test_entity_paths_and_frames(recording):
    rows = chunk_rows(recording)
    m = entity_name("deform_wm[learned]")
    assert m == "deform_wm_learned_"
    for method in (m, "noop"):
        for k in range(2):
            root = f"/{method}/goal_{k}"
            assert rows[f"{root}/camera"]["grip"] == GRIPS + 1  # grip 0 (start) + one per grip
            assert rows[f"{root}/world/particles"]["grip"] == GRIPS + 1
            assert rows[f"{root}/goal_image"]["grip"] == 1
            assert rows[f"{root}/world/goal_particles"]["<static>"] == 1
            assert rows[f"{root}/world/fingers"]["grip"] == GRIPS
            assert rows[f"{root}/action"]["grip"] == GRIPS
            assert rows[f"{root}/metrics/chamfer_l2"]["grip"] == GRIPS + 1
            assert rows[f"{root}/plan/grip_1/cem_cost"]["cem_iter"] == 5
            assert rows[f"{root}/plan/cem_cost_by_iter"]["grip"] == 1


def test_rrd_verify(recording):
    out = subprocess.run([str(RERUN_BIN), "rrd", "verify", str(recording)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    # A truncated file (a crash mid-write without flush) must not verify: the check can fail.
    broken = recording.with_name("broken.rrd")
    broken.write_bytes(recording.read_bytes()[: recording.stat().st_size // 2])
    bad = subprocess.run([str(RERUN_BIN), "rrd", "verify", str(broken)], capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0


def test_particles_subsampled_and_small(recording):
    from rerun.experimental import RrdReader

    for chunk in RrdReader(recording).stream():
        if str(chunk.entity_path).endswith("world/particles"):
            batch = chunk.to_record_batch()
            col = [c for c in batch.schema.names if c.endswith("Points3D:positions")][0]
            assert len(batch.column(col)[0]) == 500
            break
    else:
        pytest.fail("no particles chunk")
    assert recording.stat().st_size < 3_000_000  # JPEG images + 500-point clouds


def count_colours(png: Path) -> int:
    import matplotlib.image

    img = (matplotlib.image.imread(png)[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    return len(np.unique(img[:, 0].astype(np.int64) << 16 | img[:, 1].astype(np.int64) << 8 | img[:, 2]))


@pytest.mark.skipif(not glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"),
                    reason="needs Mesa's lavapipe Vulkan driver (Debian: apt-get install mesa-vulkan-drivers)")
def test_headless_screenshot_not_blank(recording, tmp_path):
    shot = tmp_path / "shot.png"
    env = dict(os.environ, WGPU_BACKEND="vulkan")
    subprocess.run([str(RERUN_BIN), "--bind", "127.0.0.1", "--port", "auto", "--headless", "--window-size", "1280x800",
                    "--screenshot-to", str(shot), str(recording)], env=env, cwd=tmp_path, timeout=120,
                   capture_output=True, check=True)
    assert shot.is_file(), "the viewer exited without writing the screenshot"
    n = count_colours(shot)
    assert n > 5000, f"screenshot has only {n} distinct colours: a blank UI, not the recording"


def test_rerun_viewer_matches_the_sdk_that_writes_the_recording():
    """The documented viewer is the rerun-sdk's own binary; another version may not read the .rrd."""
    import rerun

    out = subprocess.run([str(RERUN_BIN), "--version"], capture_output=True, text=True, timeout=60, check=True)
    assert rerun.__version__ in out.stdout.split(), out.stdout
