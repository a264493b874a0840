"""Training: no collapse in a tiny run; the real lerobot-train and deform-train end to end."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.wm_fixtures import IMAGE_KEY, TINY_FLAGS, tiny_config, tiny_grip_dataset, tiny_real_export  # noqa: F401

from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "2"}
COLLAPSE_THRESHOLD = 0.2  # per-dimension std of the embeddings, averaged over dimensions


def load_samples(root, repo_id, cfg):
    from lerobot.datasets import LeRobotDataset

    deltas = {IMAGE_KEY: list(map(float, cfg.observation_delta_indices)),
              "action": list(map(float, cfg.action_delta_indices))}
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=deltas, video_backend="pyav")
    keys = (IMAGE_KEY, f"{IMAGE_KEY}_is_pad", "action", "action_is_pad")
    return [{k: ds[i][k] for k in keys} for i in range(len(ds))]


def tiny_run(samples, steps=70, **overrides):
    torch.manual_seed(0)
    cfg = tiny_config(**overrides)
    policy = DeformWMPolicy(cfg).train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    rng = np.random.default_rng(0)
    stds, mses = [], []
    for _ in range(steps):
        idx = rng.choice(len(samples), size=4, replace=False)
        batch = {k: torch.stack([samples[i][k] for i in idx]) for k in samples[0]}
        loss, info = policy.forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
        stds.append(info["embed_std"])
        mses.append(info["mse"])
    return np.array(stds), np.array(mses)


def test_learned_encoder_does_not_collapse_in_a_tiny_run(tiny_grip_dataset):
    root, repo_id = tiny_grip_dataset
    samples = load_samples(root, repo_id, tiny_config())
    stds_vc, mses_vc = tiny_run(samples, recon_weight=0.0, vc_var_weight=1.0, vc_cov_weight=0.04)  # VICReg
    assert stds_vc[-10:].mean() > COLLAPSE_THRESHOLD, stds_vc
    assert mses_vc[-10:].mean() < mses_vc[:3].mean()  # it learned something meanwhile
    stds, mses = tiny_run(samples)  # the default, patch reconstruction: the embeddings contract
    # (0.055 here, measured; 0.58 at step 200 of the paper-size run) but stay apart ...
    # control: the same run with neither term collapses toward a constant
    stds_free, mses_free = tiny_run(samples, recon_weight=0.0, vc_var_weight=0.0, vc_cov_weight=0.0)
    assert stds_free[-10:].mean() < 0.5 * stds[-10:].mean(), (stds_free, stds)  # ... 3x the control's
    assert stds_free[-10:].mean() < 0.5 * stds_vc[-10:].mean(), (stds_free, stds_vc)
    assert mses_free[-10:].mean() < mses_vc[-10:].mean()  # ... and "wins" on MSE by doing so


def run(cmd, cwd):
    proc = subprocess.run(cmd, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{cmd}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-5000:]}"
    return proc


def test_real_lerobot_train_then_from_pretrained_select_action(tiny_real_export, tmp_path):
    root, repo_id = tiny_real_export
    out = tmp_path / "out"
    run([str(BIN / "lerobot-train"), "--policy.discover_packages_path=policies.deform_wm", "--policy.type=deform_wm",
         "--policy.device=cpu", "--policy.push_to_hub=false", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
         "--dataset.video_backend=pyav", "--steps=3", "--batch_size=4", "--num_workers=0", f"--output_dir={out}",
         "--wandb.enable=false", *TINY_FLAGS], cwd=REPO)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "config.json").is_file()
    # plain lerobot-train: the camera geometry came from the dataset's meta, and the checkpoint carries its simulator
    assert json.loads((ckpt / "config.json").read_text())["camera_view_size"] == 0.5
    exported = json.loads((root / "meta" / "deform_sim.json").read_text())
    carried = json.loads((ckpt / "deform_sim.json").read_text())
    assert {k: carried[k] for k in ("sim", "grip", "render")} == {k: exported["export"][k] for k in ("sim", "grip", "render")}
    assert carried["camera"] == exported["camera"]
    policy = DeformWMPolicy.from_pretrained(ckpt)
    assert policy.config.depth == 1 and policy.config.width == 32 and policy.simulator_meta["sim"]["n_particles"] == 1000
    from lerobot.datasets import LeRobotDatasetMetadata

    stats = LeRobotDatasetMetadata(repo_id, root=root).stats["action"]
    torch.testing.assert_close(policy.action_low, torch.as_tensor(stats["min"], dtype=torch.float32))
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
    frame, goal = ds[0][IMAGE_KEY][None], ds[2][IMAGE_KEY][None]  # before grip 1, after grip 2
    action = policy.select_action({IMAGE_KEY: frame, "observation.images.goal": goal})
    assert action.shape == (1, 4)
    assert (action >= policy.action_low).all() and (action <= policy.action_high).all()
    actions, info = policy.plan(frame, goal)
    assert actions.shape == (1, 2, 4) and info["final_cost"].shape == (1,)


def test_deform_train_writes_curves_and_card(tiny_real_export, tmp_path):
    root, repo_id = tiny_real_export
    out = tmp_path / "dt"
    run([str(BIN / "deform-train"), f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
         "--dataset.video_backend=pyav", "--epochs=2", "--batch_size=4", "--num_workers=0", f"--output_dir={out}",
         "--policy.multistep_weight=0.25", "--policy.dynamics_input_noise=0.125", *TINY_FLAGS],
        cwd=tmp_path)  # cwd outside the repo: the console script must find everything
    curves = json.loads((out / "curves.json").read_text())
    assert curves["steps_per_epoch"] == 3  # train split: 3 episodes x 3 frames = 9 frames, batch 4
    # one checkpoint per epoch, the curves computed from them after training (epoch 0: the initial policy)
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.name != "last") == ["000003", "000006"]
    assert [p["epoch"] for p in curves["train"]] == [p["epoch"] for p in curves["val"]] == [0.0, 1.0, 2.0]
    assert curves["train"][0]["mse"] != curves["train"][-1]["mse"]  # the points come from different weights
    assert all(np.isfinite(p["mse"]) for p in curves["train"] + curves["val"])
    assert all(p["copy_mse"] > 0 for p in curves["val"])  # the no-change baseline, in the same latents
    assert (out / "loss_curves.png").stat().st_size > 1000
    train_cfg = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text())
    assert train_cfg["dataset"]["episodes"] == [0, 1, 2] and train_cfg["steps"] == 6
    card = (out / "checkpoints" / "last" / "pretrained_model" / "README.md").read_text()
    assert "{{evaluation}}" in card and f"{curves['val'][-1]['mse']:.5f}" in card and "| `depth` | `1` |" in card
    # the training levers a reader needs to compare two cards (issue 11's), as they were set
    assert "| `multistep_weight` | `0.25` |" in card and "| `dynamics_input_noise` | `0.125` |" in card
    assert "| `ensemble_size` | `1` |" in card and "members' variance" not in card
    windows = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())["cem_prior_actions"]
    assert f"latent cost on 2 x 2 patch averages, first the {len(windows)} training grip sequences" in card
    # deform-eval takes a run folder for its finished model, and refuses it while checkpoints/last is
    # an intermediate one (the run still training: last points at its newest save), naming the step
    from eval.evaluate import checkpoint_step, resolve_checkpoint

    last = out / "checkpoints" / "last"
    assert resolve_checkpoint(str(out)) == last / "pretrained_model" and checkpoint_step(last / "pretrained_model") == (6, 6)
    last.unlink()
    last.symlink_to("000003")
    with pytest.raises(ValueError, match=r"checkpoints/last is step 3 of the run's 6 .* Wait for checkpoints/000006, "
                                         r"or pass .*checkpoints/000003 to evaluate that checkpoint on purpose"):
        resolve_checkpoint(str(out))
    assert checkpoint_step(resolve_checkpoint(str(out / "checkpoints" / "000003"))) == (3, 6)
    last.unlink()
    last.symlink_to("000006")
    # resumed as with lerobot-train: lerobot's own train_config.json, and the curves grow by the new checkpoint
    run([str(BIN / "deform-train"), f"--config_path={out / 'checkpoints/last/pretrained_model/train_config.json'}",
         "--resume=true", "--steps=9"], cwd=tmp_path)
    resumed = json.loads((out / "curves.json").read_text())
    assert [p["step"] for p in resumed["val"]] == [0, 3, 6, 9] and resumed["val"][:3] == curves["val"]
    assert [p["frames"] for p in resumed["train"]] == [9] * 4 and resumed["max_frames"] == 512
    # the curves pass on fewer frames (evenly spaced), then skipped: flags of deform-train, not lerobot-train's
    run([str(BIN / "deform-train"), f"--config_path={out / 'checkpoints/last/pretrained_model/train_config.json'}",
         "--resume=true", "--steps=12", "--curves.max_frames=2"], cwd=tmp_path)
    fewer = json.loads((out / "curves.json").read_text())
    assert [p["frames"] for p in fewer["train"]] == [9, 2, 2, 2, 2] and [p["frames"] for p in fewer["val"]] == [3, 2, 2, 2, 2]
    assert fewer["train"][:1] == resumed["train"][:1] and fewer["train"][3]["mse"] != resumed["train"][3]["mse"]
    card_path = out / "checkpoints" / "last" / "pretrained_model" / "README.md"
    assert "scored on 2 train frames and 2 val frames, at most 2 per split, evenly spaced" in card_path.read_text()
    run([str(BIN / "deform-train"), f"--config_path={out / 'checkpoints/last/pretrained_model/train_config.json'}",
         "--resume=true", "--steps=15", "--curves.enable=false"], cwd=tmp_path)
    assert json.loads((out / "curves.json").read_text()) == fewer  # not recomputed, not overwritten
    assert "not computed: `--curves.enable=false`" in card_path.read_text()
    assert (out / "checkpoints" / "000015").is_dir()
