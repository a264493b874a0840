"""deform-export under bad input and faults: refused before any work, one-line errors, nothing
partial or stale left behind, a clean terminal, and `--verify` finding broken files."""

import dataclasses
import errno
import gc
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deform_dataset.config import GripConfig, SimConfig
from deform_dataset.export import ExportConfig, export
from tests.sim_fixtures import tiny_render

EXE = Path(sys.executable).with_name("deform-export")
TINY_FLAGS = ["--episodes=2", "--val_episodes=1", "--grips=1", "--sim.n_particles=1000", "--sim.grid_size=32",
              "--render.image_size=256"]


def one_episode(root: Path, **overrides) -> ExportConfig:
    return ExportConfig(root=root, repo_id="local/rel", episodes=1, val_episodes=0, grips=1,
                        sim=SimConfig(n_particles=1000, grid_size=32), render=tiny_render(), **overrides)


def cli(*args, timeout=300):
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("grip, message", [
    (GripConfig(x_range=(2.0, 3.0)), r"--grip.x_range=\[2.0, 3.0\] leaves the simulation domain"),
    (GripConfig(y_range=(0.15, 0.3)), r"--grip.y_range=\[0.15, 0.3\] never reaches the material"),
    (GripConfig(r_range=(1.0, -1.0)), r"--grip.r_range=\[1.0, -1.0\] is inverted"),
    (GripConfig(z_range=(-0.1, 0.1), sample_z_range=(0.0, 0.05)), r"--grip.z_range=\[-0.1, 0.1\] leaves"),
    (GripConfig(sample_z_range=(0.0, 0.3)), r"--grip.sample_z_range=\[0.0, 0.3\] is not inside --grip.z_range"),
    (GripConfig(z_range=(0.0, 0.4), sample_z_range=(0.25, 0.4)), r"--grip.sample_z_range=\[0.25, 0.4\] never reaches"),
    (GripConfig(sample_xy_std=-0.01), r"--grip.sample_xy_std=-0.01"),
])
def test_grip_workspace_and_distribution_refused_before_any_work(tmp_path, grip, message):
    with pytest.raises(ValueError, match=message):
        export(one_episode(tmp_path / "ds", grip=grip))
    assert list(tmp_path.iterdir()) == []  # not even a staging folder


def test_cli_errors_are_one_line_naming_the_flag(tmp_path):
    cases = [(["--episode=2"], "--episode is a group of flags, not a value; did you mean --episodes?"),
             (["--episods=2"], "--episods is an unknown flag; did you mean --episodes?"),
             (['--grip.r_range=[1.0,-1.0]'], "--grip.r_range=[1.0, -1.0] is inverted"),
             (["--sim.n_particles=abc"], "--sim.n_particles: Couldn't parse 'abc' into an int")]
    for args, expected in cases:
        out = cli(f"--root={tmp_path / 'x'}", *args)
        assert out.returncode == 1, (args, out.stderr)
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"deform-export: error: {expected}"), (args, out.stderr[-2000:])
    assert not any(tmp_path.iterdir())
    debug = cli(f"--root={tmp_path / 'x'}", "--sim.n_particles=0", "--debug=true")
    assert debug.returncode != 0 and "Traceback" in debug.stderr  # the traceback on request


def test_interrupt_and_bugs():
    from deform_dataset.cli import run_main

    def interrupted(argv):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        run_main("deform-export", interrupted, [])
    assert e.value.code == 130

    def bug(argv):
        raise IndexError("a genuine bug")

    with pytest.raises(IndexError):  # a bug keeps its traceback
        run_main("deform-export", bug, [])


def test_interrupt_message(capsys):
    from deform_dataset.cli import run_main

    with pytest.raises(SystemExit):
        run_main("deform-export", lambda argv: (_ for _ in ()).throw(KeyboardInterrupt()), [])
    assert "deform-export: interrupted; re-run the same command to resume" in capsys.readouterr().err


def test_a_worker_that_dies_is_an_error_and_keeps_the_finished_episodes(tmp_path):
    import multiprocessing as mp
    import signal
    import threading
    import time

    before = set(mp.active_children())

    def kill_one_worker() -> None:  # as the kernel's OOM killer would, while it simulates
        for _ in range(600):
            workers = set(mp.active_children()) - before
            if len(workers) == 2:
                time.sleep(1.0)
                os.kill(next(iter(workers)).pid, signal.SIGKILL)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    cfg = dataclasses.replace(one_episode(tmp_path / "ds", workers=2), episodes=4)
    with pytest.raises(RuntimeError, match=r"^a simulation worker process died \(.*\); the episodes simulated so far "
                                           r"stay in .*staging.*: rerun the same command to go on"):
        export(cfg)
    killer.join()
    assert set(mp.active_children()) == before
    assert not cfg.root.exists() and cfg.staging.exists()  # no dataset that looks complete; the cache stays


def test_a_failed_write_leaves_no_dataset_folder_behind(tmp_path, monkeypatch):
    """The datasets are open while episodes are written (during the simulation with workers): after
    a failure LeRobot's finalizers must not write their metadata again into the removed folders."""
    import deform_dataset.export as ex

    real_check = ex.check_no_dropped_frames

    def drop_in_episode_1(ds, root, episode):
        if episode == 1:
            raise RuntimeError(f"{root}: episode 1: dropped frames (injected)")
        real_check(ds, root, episode)

    monkeypatch.setattr(ex, "check_no_dropped_frames", drop_in_episode_1)
    cfg = dataclasses.replace(one_episode(tmp_path / "ds"), episodes=2)
    with pytest.raises(RuntimeError, match="episode 1: dropped frames") as failure:
        export(cfg)
    failure = None  # its traceback held the open datasets, with episode 0 written
    gc.collect()
    assert not cfg.root.exists() and len(list((cfg.staging / "episodes").glob("*.npz"))) == 2
    assert not (cfg.staging / "grip").exists() and not (cfg.staging / "frames").exists()


def test_overwrite_without_frames_removes_the_stale_frames_dataset(tmp_path):
    root = tmp_path / "ds"
    export(one_episode(root))
    assert (tmp_path / "ds_frames" / "meta" / "info.json").is_file()
    with pytest.raises(FileExistsError, match="control-rate sibling"):  # not silently left beside the new one
        shutil.rmtree(root)
        export(one_episode(root, frames=False))
    export(one_episode(root, frames=False, overwrite=True))
    assert not (tmp_path / "ds_frames").exists()
    card = (root / "README.md").read_text()
    assert "No control-rate dataset was written" in card and "Its sibling" not in card


def test_full_disk_is_one_line_with_the_space_needed_and_leaves_no_partial_file(tmp_path, monkeypatch):
    import deform_dataset.export as ex

    def full_disk(path, **arrays):
        Path(path).write_bytes(b"PK\x03\x04 partial")  # what a real full disk leaves: a partial file
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ex.np, "savez", full_disk)
    cfg = one_episode(tmp_path / "ds")
    with pytest.raises(OSError, match=r"not enough disk space .* needs about \d+\.\d\d GB, .* GB free") as e:
        export(cfg)
    assert "\n" not in str(e.value)
    assert not list(tmp_path.rglob("*.tmp.npz")) and not cfg.root.exists()
    assert (cfg.staging / "export.log").is_file()  # the library output of the failed run is kept
    monkeypatch.undo()
    # Checked before any work, too: nothing is simulated when the space is not there.
    monkeypatch.setattr(ex.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 10**12 - 1000, 1000))
    shutil.rmtree(cfg.staging)
    with pytest.raises(OSError, match="not enough disk space"):
        export(one_episode(tmp_path / "ds"))
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def cli_export(tmp_path_factory):
    """A tiny export through the console script, its terminal output captured."""
    root = tmp_path_factory.mktemp("cli") / "ds"
    out = cli(f"--root={root}", *TINY_FLAGS, "--repo_id=local/rel")
    assert out.returncode == 0, out.stderr[-3000:]
    return root, out


def test_terminal_shows_one_bar_per_stage_and_a_summary(cli_export):
    _, out = cli_export
    text = out.stdout + out.stderr
    for chatter in ("Svt[", "Map:", "Starting second pass", "[Taichi]", "examples/s"):
        assert chatter not in text, chatter
    lines = [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()]
    rated = [ln for ln in lines if re.search(r"<\d\d:\d\d, +\d+\.\d+(ep/s|s/ep)\]$", ln)]  # ETA and rate
    assert {ln.split(":")[0] for ln in rated} == {"simulating episodes", "writing LeRobot datasets"}, lines
    assert "exported 2 episodes" in out.stdout and "grip-level dataset:" in out.stdout
    workers = min(len(os.sched_getaffinity(0)), 2)  # the default: one per CPU, at most one per episode
    assert re.search(rf"^  simulate \d+ s on {workers} workers?[ ;]", out.stdout, re.M), out.stdout
    others = [ln for ln in lines if not ln.startswith(("simulating episodes", "writing LeRobot datasets"))]
    assert len(others) <= 8, others  # the summary and nothing else


def test_verify_passes_a_good_export_and_names_each_broken_file(cli_export, tmp_path):
    root, _ = cli_export
    good = cli("--verify", str(root))
    assert good.returncode == 0, good.stdout + good.stderr
    assert "2 episodes" in good.stdout and "2 particle files" in good.stdout
    bad = tmp_path / "ds"
    shutil.copytree(root, bad)
    shutil.copytree(root.with_name("ds_frames"), tmp_path / "ds_frames")
    npz = bad / "particles" / "episode_000001.npz"
    npz.write_bytes(npz.read_bytes()[: npz.stat().st_size // 2])
    video = next((tmp_path / "ds_frames" / "videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size * 2 // 3])
    np.savez(bad / "particles" / "episode_000000.npz", positions=np.zeros((2, 5, 3), np.float32),
             actions=np.zeros((1, 4), np.float32))
    out = cli(f"--verify={bad}")
    assert out.returncode == 1
    assert f"{npz}: unreadable" in out.stdout
    assert f"{video}:" in out.stdout and ("frames decodable" in out.stdout or "not decodable" in out.stdout)
    assert "episode_000000.npz: positions is float32 (2, 5, 3), expected float32 (2, 1000, 3)" in out.stdout
    assert "actions differ" in out.stdout and "4 problem(s)" in out.stderr
    next((bad / "data").rglob("*.parquet")).unlink()
    assert "file-000.parquet: missing" in cli("--verify", str(bad)).stdout
