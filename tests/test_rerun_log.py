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
    n = headless_screenshot_colours(recording, tmp_path / "shot.png")
    assert n > 5000, f"screenshot has only {n} distinct colours: a blank UI, not the recording"


def test_rerun_viewer_matches_the_sdk_that_writes_the_recording():
    """The documented viewer is the rerun-sdk's own binary; another version may not read the .rrd."""
    import rerun

    out = subprocess.run([str(RERUN_BIN), "--version"], capture_output=True, text=True, timeout=60, check=True)
    assert rerun.__version__ in out.stdout.split(), out.stdout


def headless_screenshot_colours(rrd: Path, shot: Path, timeout_s: float = 100) -> int:
    """A headless viewer on 127.0.0.1 screenshotted until the recording shows. `--screenshot-to`
    shoots at a fixed moment, before a loaded machine has read the file: a blank UI, by chance."""
    import socket
    import time

    from rerun.experimental import ViewerClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = subprocess.Popen([str(RERUN_BIN), "--bind", "127.0.0.1", "--port", str(port), "--headless",
                               "--window-size", "1280x800", str(rrd)], env=dict(os.environ, WGPU_BACKEND="vulkan"),
                              cwd=shot.parent, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    n, deadline = 0, time.monotonic() + timeout_s
    try:
        while n <= 5000 and time.monotonic() < deadline:
            time.sleep(3)
            try:
                ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy").save_screenshot(str(shot))
            except Exception:  # noqa: BLE001 - the viewer is not listening yet
                continue
            for _ in range(20):
                if shot.is_file() and shot.stat().st_size:
                    break
                time.sleep(0.5)
            try:
                n = count_colours(shot)
            except (OSError, ValueError, SyntaxError):  # not written (completely) yet
                n = 0
    finally:
        viewer.terminate()
        viewer.wait(10)
    return n


def views(item):
    """Every view under a blueprint container."""
    if hasattr(item, "origin"):
        return [item]
    return [v for c in item.contents for v in views(c)]


def test_blueprint_one_goal_per_tab_and_each_metric_on_its_own_axis():
    from eval.rerun_log import METRIC_PLOTS, build_blueprint

    methods = ["deform_wm[learned]", "noop", "random", "replay"]
    tabs = build_blueprint(methods, 12).root_container.contents
    assert [t.name for t in tabs] == [f"goal {k}" for k in range(12)]  # one rollout per method, seen large
    for k, tab in enumerate(tabs):
        vs = views(tab)
        cameras = [v.origin for v in vs if type(v).__name__ == "Spatial2DView" and str(v.origin).endswith("/camera")]
        assert cameras == [f"{entity_name(m)}/goal_{k}/camera" for m in methods]  # side by side
        assert all(f"goal_{k}/" in str(v.origin) or str(v.origin) == "/" for v in vs)  # nothing of other goals
        plots = [v for v in vs if type(v).__name__ == "TimeSeriesView" and "metrics" in str(v.contents)]
        for plot, metric in zip(plots, METRIC_PLOTS, strict=True):
            assert all(str(c).endswith(f"/metrics/{metric}") for c in plot.contents), plot.contents  # one metric a plot
            assert len(plot.contents) == len(methods)
