"""deform-train and deform-eval on bad input: one line naming the flag, file or value (a traceback
only for bugs or on request), Ctrl-C says how to go on, and broken files are named."""

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.wm_fixtures import TINY_FLAGS, tiny_config, write_synthetic_grip_dataset

from policies import cli

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def one_line_error(cmd, expected: str, timeout=300):
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert lines and expected in lines[-1], proc.stderr[-3000:]
    return lines[-1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "grips"
    write_synthetic_grip_dataset(root, repo_id="local/cli", episodes=3, val_episodes=1)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from tests.eval_fixtures import make_tiny_checkpoint

    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "run")


# ---- the wrapper itself -------------------------------------------------------------------------
def test_draccus_wrapping_shows_the_configs_own_message():
    @dataclass
    class Cfg:
        encoder: str = "learned"

        def __post_init__(self):
            if self.encoder not in ("learned", "dinov2"):
                raise ValueError(f"policy.encoder={self.encoder!r}: expected one of ('learned', 'dinov2')")

    with pytest.raises(Exception) as e:
        cli.parse(Cfg, ["--encoder=resnet"])
    assert "Couldn't instantiate" in str(e.value)  # what draccus says ...
    assert cli.user_message(e.value) == "policy.encoder='resnet': expected one of ('learned', 'dinov2')"  # ... and us
    with pytest.raises(ValueError, match="--encodr is an unknown flag; did you mean --encoder?"):
        cli.parse(Cfg, ["--encodr=x"])


def test_interrupt_bug_and_debug(capsys, monkeypatch):
    def interrupted(argv):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        cli.run_main("deform-eval", interrupted, [])
    assert e.value.code == 130 and "deform-eval: interrupted; re-run the same command" in capsys.readouterr().err
    with pytest.raises(IndexError):  # a genuine bug keeps its traceback
        cli.run_main("deform-eval", lambda argv: [][1], [])

    def user_error(argv):
        assert argv == ["--x=1"]  # --debug is not passed on
        raise ValueError("--x=1: expected 2")

    with pytest.raises(SystemExit, match="^deform-eval: error: --x=1: expected 2$"):
        cli.run_main("deform-eval", user_error, ["--x=1"])
    with pytest.raises(ValueError):
        cli.run_main("deform-eval", user_error, ["--x=1", "--debug=true"])
    monkeypatch.setenv("DEFORM_DEBUG", "1")
    with pytest.raises(ValueError):
        cli.run_main("deform-eval", user_error, ["--x=1"])


# ---- broken files are named ---------------------------------------------------------------------
def test_broken_dataset_files_are_named(dataset, tmp_path):
    from policies.deform_wm.files import check_dataset_files

    check_dataset_files(dataset)  # the intact dataset passes
    for damage, expected in (("rm parquet", "missing"), ("rm mp4", "missing"), ("cut mp4", "truncated")):
        broken = tmp_path / damage.replace(" ", "_")
        shutil.copytree(dataset, broken)
        target = next(broken.rglob("*.parquet" if "parquet" in damage else "*.mp4"))
        target = next((broken / "data").rglob("*.parquet")) if "parquet" in damage else target
        if damage.startswith("rm"):
            target.unlink()
        else:
            target.write_bytes(target.read_bytes()[: target.stat().st_size * 2 // 3])
        with pytest.raises((FileNotFoundError, ValueError), match=f"{target}: {expected}"):
            check_dataset_files(broken)


def test_truncated_safetensors_is_named(checkpoint, tmp_path):
    from eval.evaluate import EvalConfig, load_policy

    ck = tmp_path / "pretrained_model"
    shutil.copytree(checkpoint, ck)
    weights = ck / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=f"{weights}: truncated"):
        load_policy(ck, EvalConfig())
    weights.write_bytes(b"\x00" * 4)
    with pytest.raises(ValueError, match=f"{weights}: not a readable safetensors file"):
        load_policy(ck, EvalConfig())


def test_corrupt_goal_file_is_named(tmp_path):
    from eval.goals import Goal, GoalSet

    img = np.zeros((224, 224, 3), np.uint8)
    goals = [Goal(0, 7, img, np.zeros((512, 512, 3), np.uint8), np.zeros((10, 3), np.float32), np.zeros((1, 4)))]
    folder = GoalSet(goals, {}, {}, {"out_size": 224}, 1, 1).save(tmp_path / "goals")
    GoalSet.load(folder)
    (folder / "goal_0.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=f"{folder / 'goal_0.npz'}: not a readable goal file"):
        GoalSet.load(folder)


def test_garbage_dinov2_weights_are_named(tmp_path):
    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    garbage = tmp_path / "dinov2_vits14_pretrain.pth"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match=f"{garbage} is not a PyTorch checkpoint"):
        DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384, encoder_weights=str(garbage)))


# ---- the console scripts ------------------------------------------------------------------------
def in_process_error(prog, fn, argv) -> str:
    with pytest.raises(SystemExit) as e:
        cli.run_main(prog, fn, argv)
    return str(e.value.code)


def test_deform_train_user_errors_are_one_line(dataset, tmp_path):
    from policies.deform_wm.train import train_cli

    args = ["--dataset.repo_id=local/cli", f"--dataset.root={dataset}", f"--output_dir={tmp_path / 'out'}", *TINY_FLAGS]
    one_line_error([str(BIN / "deform-train"), *args, "--policy.encoder=resnet"],
                   "deform-train: error: policy.encoder='resnet': expected one of")
    assert in_process_error("deform-train", train_cli, [*args, "--dataset.epsiodes=[0]"]) == (
        "deform-train: error: --dataset.epsiodes is an unknown flag; did you mean --dataset.episodes?")
    assert in_process_error("deform-train", train_cli, [*args, "--curves.max_frames=0"]) == (
        "deform-train: error: --curves.max_frames=0: expected >= 1 (or None: all frames)")
    assert in_process_error("deform-train", train_cli, [*args, "--curves.max_frame=9"]) == (
        "deform-train: error: --curves.max_frame is an unknown flag; did you mean --curves.max_frames?")
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    parquet = next((broken / "data").rglob("*.parquet"))
    parquet.unlink()
    msg = in_process_error("deform-train", train_cli, [args[0], f"--dataset.root={broken}", *args[2:]])
    assert msg.startswith(f"deform-train: error: {parquet}: missing"), msg
    assert not (tmp_path / "out").exists()


def test_deform_eval_user_errors_are_one_line(tmp_path):
    from eval.evaluate import run_cli

    ev = [f"--output_dir={tmp_path / 'out'}", "--sim.n_particles=1000"]
    one_line_error([str(BIN / "deform-eval"), *ev, "--plan.sample=3"],
                   "deform-eval: error: --plan.sample is an unknown flag; did you mean --plan.samples?")
    assert in_process_error("deform-eval", run_cli, [*ev, "--grip.x_range=[0.3,0.4]"]).startswith(
        "deform-eval: error: --grip.x_range=[0.3, 0.4] never reaches the material")
    assert not (tmp_path / "out").exists()


def test_setup_env_refuses_a_full_disk_before_pip(tmp_path):
    """A new venv on a disk without room fails at once, naming the folder and the space, and creates
    nothing (CI once stopped in the middle of pip with "No space left on device")."""
    (tmp_path / "scripts").mkdir()
    shutil.copy(Path(__file__).parents[1] / "scripts" / "setup_env.sh", tmp_path / "scripts")
    proc = subprocess.run(["bash", str(tmp_path / "scripts" / "setup_env.sh")], capture_output=True, text=True,
                          timeout=120, env={**ENV, "DEFORM_WM_MIN_FREE_GB": "1000000"})
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"error: {tmp_path} has" in proc.stderr and "needs about 1000000 GB" in proc.stderr, proc.stderr
    assert not (tmp_path / ".venv").exists()
