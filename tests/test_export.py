"""deform-export end to end through the real LeRobotDataset, on a tiny configuration."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from deform_dataset.config import SimConfig
from deform_dataset.export import ExportConfig, export
from tests.sim_fixtures import tiny_render

REPO = Path(__file__).resolve().parent.parent


def tiny_export(root: Path, **overrides) -> ExportConfig:
    # In this process (the default would spawn one worker per CPU, seconds each to start under
    # pytest-xdist); the default's own pool runs in test_export_reliability's console-script export.
    return ExportConfig(root=root, repo_id="local/tiny", episodes=3, val_episodes=1, grips=2,
                        sim=SimConfig(n_particles=1000, grid_size=32), render=tiny_render(), **{"workers": 1, **overrides})


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export") / "tiny"
    cfg = tiny_export(root)
    summary = export(cfg, command="deform-export --episodes=3 (test)")
    return cfg, summary


def test_grip_level_dataset_round_trip_with_history(exported):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg, summary = exported
    assert summary["grip_frames"] == 3 * 3 and summary["control_frames"] == 3 * (2 * 40 + 1)
    ds = LeRobotDataset("local/tiny", root=cfg.root, video_backend="pyav",
                        delta_timestamps={"observation.images.top": [-2, -1, 0, 1], "action": [-2, -1, 0]})
    assert ds.meta.total_episodes == 3 and len(ds) == 9 and ds.fps == 1
    assert ds.meta.info.splits == {"train": "0:2", "val": "2:3"}
    assert ds.features["action"]["names"] == ["x", "y", "z", "r"]
    sample = ds[3]  # first frame of episode 1: the history is padding
    assert sample["observation.images.top"].shape == (4, 3, 224, 224)
    assert sample["observation.images.top_is_pad"].tolist() == [True, True, False, False]
    last = ds[5]  # last frame of episode 1: the +1 target lies beyond the episode
    assert last["observation.images.top_is_pad"].tolist() == [False, False, False, True]
    particles = np.load(cfg.root / "particles" / "episode_000001.npz")
    assert particles["positions"].shape == (3, 1000, 3) and particles["positions"].dtype == np.float32
    assert particles["actions"].shape == (2, 4)
    # The dataset's actions are the grips that moved those particles.
    assert np.allclose(ds[3]["action"][-1].numpy(), particles["actions"][0])
    assert np.allclose(ds[4]["action"][-1].numpy(), particles["actions"][1])
    # Grip-level frames are the control-rate frames at the grip boundaries.
    frames = LeRobotDataset("local/tiny_frames", root=cfg.frames_root, video_backend="pyav")
    assert frames.fps == 13 and len(frames) == 3 * 81
    grip_img = LeRobotDataset("local/tiny", root=cfg.root, video_backend="pyav")[4]["observation.images.top"]
    frame_img = frames[81 + 40]["observation.images.top"]
    assert (grip_img - frame_img).abs().mean() < 0.02  # equal up to video compression


def test_export_reports_where_its_time_went(exported):
    from deform_dataset.export import stage_line

    _, summary = exported
    st = summary["stages_s"]
    assert st["physics_s"] > 0 and st["render_s"] > 0 and st["encode_s"] > 0 and st["write_s"] > 0
    # One worker: its physics and rendering happen inside the simulation stage, and the stages in the export.
    assert st["physics_s"] + st["render_s"] <= st["simulate_wall_s"]
    assert st["simulate_wall_s"] + st["encode_s"] + st["write_s"] <= summary["wall_time_s"] + 0.1
    line = stage_line(st)
    assert line.startswith(f"simulate {st['simulate_wall_s']:.0f} s on 1 worker (summed over workers: physics") and "encode" in line
    assert "physics" not in stage_line({**st, "physics_s": None, "render_s": None})  # Ray: not measured


def test_card_and_simulator_metadata(exported):
    cfg, _ = exported
    card = (cfg.root / "README.md").read_text()
    for needed in ("observation.images.top", "metres", "deform-export --episodes=3 (test)", "E = 5000.0 Pa", "{\"train\": \"0:2\""):
        assert needed in card, needed
    assert "{{" not in card
    meta = json.loads((cfg.root / "meta" / "deform_sim.json").read_text())
    assert meta["export"]["sim"]["n_particles"] == 1000


def test_readme_viz_commands_work_from_a_clone(exported, tmp_path):
    """The README's lerobot-dataset-viz command, run as written (venv's bin on PATH, headless --save
    form), writes the recording its `rerun --bind 127.0.0.1 ...` line opens."""
    cfg, _ = exported
    lines = (REPO / "README.md").read_text().splitlines()
    path_line = next(ln for ln in lines if ln.startswith("export PATH=") and ".venv/bin" in ln)
    viz = next(ln for ln in lines if ln.startswith("lerobot-dataset-viz "))
    view = next(ln for ln in lines if ln.startswith("rerun --bind 127.0.0.1 ") and "viz" in ln)
    subst = lambda ln: (ln.replace("local/plasticine_grips", "local/tiny").replace("outputs/datasets/plasticine_grips", str(cfg.root))
                        .replace("local_plasticine_grips", "local_tiny").replace("outputs/viz", str(tmp_path / "viz")))
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"} | {"PATH": "/usr/bin:/bin"}
    proc = subprocess.run(["bash", "-c", f"{path_line}\n{subst(viz)} --num-workers 0"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rrd = Path(subst(view).split()[-1])
    assert rrd.is_file() and rrd.stat().st_size > 10_000


def test_workers_default_to_one_per_cpu_at_the_simulators_threads():
    cpus = len(os.sched_getaffinity(0))
    assert ExportConfig().resolved_workers() == cpus
    assert ExportConfig(sim=SimConfig(num_threads=2)).resolved_workers() == max(1, cpus // 2)
    assert ExportConfig(sim=SimConfig(arch="cuda")).resolved_workers() == 1  # one GPU, not one per CPU
    assert ExportConfig(workers=3).resolved_workers() == 3
    with pytest.raises(ValueError, match=r"^--workers=0: expected >= 1 \(or leave it out: one per CPU\)$"):
        ExportConfig(workers=0).validate()


def test_two_workers_give_the_same_bytes_as_one(exported, tmp_path):
    cfg, _ = exported
    other = tiny_export(tmp_path / "par", workers=2, frames=False)
    st, wall = (lambda summary: (summary["stages_s"], summary["wall_time_s"]))(export(other))
    # Episodes are written as they land in the cache: that encoding is part of the simulation stage.
    assert 0 <= st["encode_in_simulate_s"] <= st["encode_s"]
    assert st["simulate_wall_s"] + st["encode_s"] - st["encode_in_simulate_s"] + st["write_s"] <= wall + 0.1
    for i in range(3):
        a = np.load(cfg.root / "particles" / f"episode_{i:06d}.npz")
        b = np.load(other.root / "particles" / f"episode_{i:06d}.npz")
        assert np.array_equal(a["positions"], b["positions"]) and np.array_equal(a["actions"], b["actions"])
    data = lambda root: pd.read_parquet(root / "data" / "chunk-000" / "file-000.parquet")
    pd.testing.assert_frame_equal(data(cfg.root), data(other.root))


def test_a_second_export_in_the_same_process_uses_its_own_settings(exported, tmp_path):
    """After `exported` (1000 particles, this process) the in-process simulator is rebuilt for the
    new settings (it once leaked from one export into the next)."""
    other = dataclasses.replace(tiny_export(tmp_path / "other"), sim=SimConfig(n_particles=500, grid_size=32),
                                episodes=1, val_episodes=0, grips=1, frames=False)
    export(other)
    assert np.load(other.root / "particles" / "episode_000000.npz")["positions"].shape[-2] == 500


def test_existing_root_is_refused_and_left_untouched(exported):
    cfg, _ = exported
    before = sorted(p.name for p in cfg.root.iterdir())
    with pytest.raises(FileExistsError, match=r"--root=.*tiny exists and is not empty; pass --overwrite=true"):
        export(tiny_export(cfg.root))
    assert sorted(p.name for p in cfg.root.iterdir()) == before


def test_interrupted_export_leaves_no_dataset_and_resumes(tmp_path, monkeypatch):
    import deform_dataset.export as ex

    cfg = tiny_export(tmp_path / "ds", frames=False)
    cfg.episodes, cfg.val_episodes = 2, 0

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated interruption while writing")

    monkeypatch.setattr(ex, "write_card", crash)
    with pytest.raises(KeyboardInterrupt):
        export(cfg)
    assert not cfg.root.exists()  # nothing LeRobotDataset could mistake for a complete dataset
    assert len(list((cfg.staging / "episodes").glob("*.npz"))) == 2  # simulated work is kept
    monkeypatch.undo()
    cfg2 = tiny_export(tmp_path / "ds", frames=False)
    cfg2.episodes, cfg2.val_episodes = 2, 0
    summary = export(cfg2)
    assert summary["episodes"] == 2 and (cfg.root / "meta" / "info.json").exists()
    assert not cfg.staging.exists()


def test_a_dropped_video_frame_stops_the_export_and_installs_nothing(tmp_path, monkeypatch):
    """LeRobot's streaming encoder drops a frame when its queue is full (a loaded machine) and only
    logs it; the export must fail rather than install videos shorter than their parquet rows."""
    import queue

    from lerobot.datasets.video_utils import StreamingVideoEncoder

    feed, calls = StreamingVideoEncoder.feed_frame, []

    def feed_with_a_full_queue(self, video_key, image):
        calls.append(video_key)
        if len(calls) != 2:
            return feed(self, video_key, image)
        real_put = self._frame_queues[video_key].put

        def full(*args, **kwargs):
            raise queue.Full
        self._frame_queues[video_key].put = full  # LeRobot's own drop path counts and logs it
        try:
            feed(self, video_key, image)
        finally:
            self._frame_queues[video_key].put = real_put

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", feed_with_a_full_queue)
    cfg = tiny_export(tmp_path / "ds", frames=False)
    cfg.episodes, cfg.val_episodes = 2, 0
    with pytest.raises(RuntimeError, match=r"episode 0: LeRobot's video encoder dropped frames"):
        export(cfg)
    assert not cfg.root.exists()
    assert len(list((cfg.staging / "episodes").glob("*.npz"))) == 2  # simulated work is kept
    monkeypatch.undo()
    summary = export(cfg)  # the same command again: the cached episodes, written whole this time
    assert summary["episodes"] == 2 and (cfg.root / "meta" / "info.json").exists()


def test_bad_inputs_are_refused_and_leave_nothing(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(PermissionError, match="cannot create"):
        export(tiny_export(blocker / "ds"))
    with pytest.raises(ValueError, match="n_particles=0"):
        export(ExportConfig(root=tmp_path / "zero", sim=SimConfig(n_particles=0)))
    with pytest.raises(ValueError, match="unstable"):
        export(ExportConfig(root=tmp_path / "dt", sim=SimConfig(dt=1.0)))
    with pytest.raises(ValueError, match="--val_episodes=5"):
        export(ExportConfig(root=tmp_path / "val", episodes=5, val_episodes=5))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_cli_reports_errors_without_a_traceback(tmp_path):
    exe = Path(sys.executable).with_name("deform-export")
    out = subprocess.run([str(exe), f"--root={tmp_path / 'x'}", "--sim.n_particles=0"], capture_output=True, text=True)
    assert out.returncode != 0
    assert "deform-export: error: sim.n_particles=0" in out.stderr and "Traceback" not in out.stderr
