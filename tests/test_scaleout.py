"""Scale-out: deform-export on Ray gives the local executor's bytes; shards written by datatrove
and merged with LeRobot's aggregate_datasets equal one export; accelerate runs lerobot-train
on 2 processes. Tiny configuration: 3 episodes of 1 grip, 500 particles, a 32^3 grid."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from deform_dataset.config import SimConfig
from deform_dataset.distributed import episode_range, select_episodes
from deform_dataset.export import ExportConfig, export
from deform_dataset.merge import MergeConfig, merge
from tests.sim_fixtures import tiny_render
from tests.wm_fixtures import IMAGE_KEY, TINY_FLAGS, tiny_real_export  # noqa: F401

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time (make test runs 2 workers)
BIN = Path(sys.executable).parent
TINY = dict(repo_id="local/scale", episodes=3, val_episodes=1, grips=1)
TINY_FLAGS_EXPORT = ["--episodes=3", "--val_episodes=1", "--grips=1", "--sim.n_particles=500", "--sim.grid_size=32",
                     "--render.image_size=256"]


def tiny(root: Path, **overrides) -> ExportConfig:
    return ExportConfig(root=root, **TINY, sim=SimConfig(n_particles=500, grid_size=32), render=tiny_render(),
                        **{"workers": 1, **overrides})


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    cfg = tiny(tmp_path_factory.mktemp("local") / "ds")
    export(cfg)
    return cfg


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_executor_writes_the_local_executors_bytes(reference, ray_local, tmp_path):
    cfg = tiny(tmp_path / "ds", executor="ray")
    export(cfg)
    for a, b in ((reference.root, cfg.root), (reference.frames_root, cfg.frames_root)):
        want, got = files(a), files(b)
        assert sorted(got) == sorted(want)
        assert any(k.endswith(".mp4") for k in want) and any(k.endswith(".parquet") for k in want)
        assert [k for k in want if want[k] != got[k]] == []  # parquet, mp4, npz, json: every byte
    assert not cfg.staging.exists()


def test_a_task_that_keeps_failing_is_named(ray_local, reference):
    """Ray retries a failed rollout, then deform-eval's error names it (a NaN grip is refused)."""
    from deform_dataset.config import GripConfig
    from deform_dataset.distributed import RayArgs
    from eval.executors import RayGripExecutor

    executor = RayGripExecutor(None, 224, (reference.sim, GripConfig(), reference.render), RayArgs(max_retries=1))
    with pytest.raises(RuntimeError, match=r"rollout 'nan grip' failed on Ray after 2 tries: "
                                           r"ValueError: grip action \[nan"):
        executor.run_many([([[np.nan, 0.0, 0.0, 0.0]], "nan grip")])


def test_shard_flags():
    cfg = ExportConfig(episodes=10, val_episodes=3, seed=5)
    assert episode_range(cfg) is None and select_episodes(cfg) is cfg
    assert [episode_range(ExportConfig(episodes=10, shard=f"{i}/3")) for i in range(3)] == [(0, 3), (3, 6), (6, 10)]
    shard = select_episodes(ExportConfig(episodes=10, val_episodes=3, seed=5, episode_range="6:10"))
    assert (shard.seed, shard.episodes, shard.val_episodes) == (11, 4, 3)  # episodes 6..9; 7, 8, 9 are val
    for flags, message in ((dict(shard="3/3"), r"--shard=3/3: expected 0 <= i < n"),
                           (dict(shard="a/b"), r"--shard='a/b': expected i/n"),
                           (dict(episode_range="4:2"), r"--episode_range=4:2: expected 0 <= a < b <= episodes=10"),
                           (dict(episode_range="0:3", shard="0/2"), "give one of the two")):
        with pytest.raises(ValueError, match=message):
            episode_range(ExportConfig(episodes=10, **flags))
    with pytest.raises(ValueError, match=r"--executor='dask': expected one of \['local', 'ray'\]"):
        ExportConfig(executor="dask").validate()
    assert "executor" not in ExportConfig().fingerprint() and "ray" not in ExportConfig().fingerprint()


def test_datatrove_shards_then_merge_equal_one_export(reference, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "merged"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "slurm_export.py"), f"--root={root}", "--tasks=2",
                           "--workers=1", f"--repo_id={TINY['repo_id']}", "--", *TINY_FLAGS_EXPORT],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    shards = sorted((tmp_path / "merged_shards").glob("shard-*[0-9]"))
    assert [json.loads((s / "meta" / "info.json").read_text())["total_episodes"] for s in shards] == [1, 2]
    for ours, ref in ((root, reference.root), (root.with_name("merged_frames"), reference.frames_root)):
        data = lambda r: pd.read_parquet(r / "data" / "chunk-000" / "file-000.parquet")  # noqa: E731
        pd.testing.assert_frame_equal(data(ours), data(ref))  # frames, episode and frame indices, timestamps
        info = lambda r: json.loads((r / "meta" / "info.json").read_text())  # noqa: E731
        assert info(ours)["splits"] == info(ref)["splits"] == {"train": "0:2", "val": "2:3"}
        assert {k: v for k, v in info(ours).items()} == info(ref)
        eps = lambda r: pd.read_parquet(r / "meta" / "episodes" / "chunk-000" / "file-000.parquet")  # noqa: E731
        keep = [c for c in eps(ref).columns if not c.startswith("stats/")]  # LeRobot re-derives index stats
        pd.testing.assert_frame_equal(eps(ours)[keep], eps(ref)[keep])
    assert files(root / "particles") == files(reference.root / "particles")
    assert (root / "meta" / "deform_sim.json").read_bytes() == (reference.root / "meta" / "deform_sim.json").read_bytes()
    merged = LeRobotDataset(TINY["repo_id"], root=root, video_backend="pyav")
    ref = LeRobotDataset(TINY["repo_id"], root=reference.root, video_backend="pyav")
    for i in range(len(ref)):  # the concatenated videos decode to the same frames
        assert (merged[i][IMAGE_KEY] == ref[i][IMAGE_KEY]).all()


def test_merge_refuses_shards_from_other_settings_or_with_gaps(reference, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(reference.root, a)
    shutil.copytree(reference.root, b)
    with pytest.raises(ValueError, match="overlapping episodes"):
        merge(MergeConfig(shards=f"{a},{b}", root=tmp_path / "m"))
    meta = json.loads((b / "meta" / "deform_sim.json").read_text())
    meta["export"]["seed"] += 3
    meta["export"]["sim"]["n_particles"] = 1000
    (b / "meta" / "deform_sim.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"other settings .*sim.n_particles: 500 vs 1000.*refusing to merge"):
        merge(MergeConfig(shards=f"{a},{b}", root=tmp_path / "m"))
    with pytest.raises(FileNotFoundError, match="not a deform-export dataset"):
        merge(MergeConfig(shards=f"{a},{tmp_path}", root=tmp_path / "m"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # nothing half-written


def test_datasets_recorded_before_a_setting_existed_append_like_its_default(reference, tmp_path):
    """A dataset exported before `sim.boundary_cells` existed (then a literal 3) was refused as
    'other settings' by deform-collect's append; it must compare as the default, and only that."""
    from eval.collect import append_episodes

    old = tmp_path / "old"
    shutil.copytree(reference.root, old)
    meta_path = old / "meta" / "deform_sim.json"
    meta = json.loads(meta_path.read_text())
    assert meta["export"]["sim"].pop("boundary_cells") == SimConfig().boundary_cells
    meta_path.write_text(json.dumps(meta))
    append_episodes(reference.root, old, tmp_path / "both", {"offline": "test"})
    n = json.loads((reference.root / "meta" / "info.json").read_text())["total_episodes"]
    assert json.loads((tmp_path / "both" / "meta" / "info.json").read_text())["total_episodes"] == 2 * n
    meta["export"]["sim"]["boundary_cells"] = 4
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="sim settings differ"):
        append_episodes(reference.root, old, tmp_path / "other", {"offline": "test"})
    assert not (tmp_path / "other").exists()


@pytest.mark.slow
def test_accelerate_two_cpu_processes_train_a_checkpoint_that_plans(tiny_real_export, tmp_path):  # noqa: F811
    import torch

    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    root, repo_id = tiny_real_export
    out = tmp_path / "out"
    # --multi_gpu on a machine without GPUs: accelerate starts 2 CPU processes joined with gloo
    # (--cpu alone would launch one process).
    cmd = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
           "--main_process_ip=127.0.0.1", f"--main_process_port={free_port()}", "--mixed_precision=no",
           "--dynamo_backend=no", str(BIN / "lerobot-train"),
           "--policy.discover_packages_path=policies.deform_wm", "--policy.type=deform_wm", "--policy.device=cpu",
           "--policy.push_to_hub=false", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
           "--dataset.video_backend=pyav", "--steps=2", "--batch_size=2", "--num_workers=0", f"--output_dir={out}",
           "--wandb.enable=false", *TINY_FLAGS]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-5000:]
    assert "Effective batch size: 2 x 2 = 4" in proc.stdout + proc.stderr, (proc.stdout + proc.stderr)[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = DeformWMPolicy.from_pretrained(ckpt)
    frame = torch.rand(1, 3, 224, 224)
    actions, info = policy.plan(frame, torch.rand(1, 3, 224, 224))
    assert actions.shape == (1, 2, 4) and np.isfinite(info["final_cost"]).all()


def test_scale_benchmark_runs():
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "scale.py"), "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "--episodes" in proc.stdout and "Ray with 2 CPUs" in proc.stdout
