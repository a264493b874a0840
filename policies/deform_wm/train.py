"""deform-train: lerobot-train for the deform_wm policy, plus loss curves and a model card.

It IS lerobot-train (same draccus TrainPipelineConfig, flags and checkpoint layout; it calls
``lerobot.scripts.lerobot_train.train``) with these conveniences:
- the policy is registered by import: no ``--policy.discover_packages_path`` needed;
- defaults unless given: ``--policy.type=deform_wm``, ``--policy.device=cpu`` without CUDA,
  ``--policy.push_to_hub=false``, ``--wandb.enable=false``, ``--num_workers=0`` (spawned
  workers oversubscribe 2 cores: 5 s/step vs 1.3 s/step measured),
  ``--dataset.episodes`` = the ``train`` split of meta/info.json;
- ``--epochs=N`` (default 10 when neither --epochs nor --steps is given) sets
  ``--steps = N * ceil(train_frames / batch_size)``; lerobot itself counts steps only;
- a hook around lerobot's ``update_policy`` records the teacher-forced train MSE of every
  step and evaluates the MSE on the ``val`` split before training and after every epoch
  (``--val_every=STEPS`` to change), so no per-epoch checkpoint has to be stored;
- writes ``OUTPUT_DIR/curves.json`` and ``OUTPUT_DIR/loss_curves.png`` (train/val MSE per
  epoch, the paper's Figures 2-3) and ``checkpoints/last/pretrained_model/README.md`` from
  ``cards/model_card.md`` (its ``{{evaluation}}`` placeholder is left for deform-eval).
A resumed run (``--config_path=.../train_config.json --resume=true``) extends curves.json.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

import torch
from tqdm import tqdm

import policies.deform_wm  # noqa: F401  (registers the policy type)

CARD_TEMPLATE = Path(__file__).resolve().parents[2] / "cards" / "model_card.md"
OWN_FLAGS = ("epochs", "val_every")


def _flag(argv: list[str], name: str) -> str | None:
    """Value of --name=V or --name V in argv (last wins), else None."""
    value = None
    for i, tok in enumerate(argv):
        if tok.startswith(f"--{name}="):
            value = tok.split("=", 1)[1]
        elif tok == f"--{name}" and i + 1 < len(argv):
            value = argv[i + 1]
    return value


def _drop(argv: list[str], name: str) -> list[str]:
    out, skip = [], False
    for i, tok in enumerate(argv):
        if skip:
            skip = False
        elif tok.startswith(f"--{name}="):
            continue
        elif tok == f"--{name}":
            skip = i + 1 < len(argv)
        else:
            out.append(tok)
    return out


def split_episodes(root: Path, split: str) -> list[int]:
    """Episode indices of meta/info.json's ``splits[split]`` ("a:b" ranges, comma-separated)."""
    info_path = Path(root) / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path} not found (--dataset.root={root})")
    splits = json.loads(info_path.read_text()).get("splits") or {}
    if split not in splits:
        raise ValueError(f"{info_path}: no {split!r} split in 'splits'={splits}")
    episodes = []
    for part in str(splits[split]).split(","):
        a, b = part.split(":")
        episodes.extend(range(int(a), int(b)))
    return episodes


def prepare_argv(argv: list[str]) -> tuple[list[str], dict]:
    """Add deform-train's defaults to lerobot-train flags; returns (argv, run facts)."""
    argv = list(argv)
    facts: dict = {"epochs": None, "steps_per_epoch": None}
    epochs = _flag(argv, "epochs")
    val_every = _flag(argv, "val_every")
    for name in OWN_FLAGS:
        argv = _drop(argv, name)
    resuming = _flag(argv, "config_path") is not None
    if not resuming:
        defaults = {"policy.type": "deform_wm", "policy.push_to_hub": "false", "wandb.enable": "false",
                    "num_workers": "0"}
        if not torch.cuda.is_available():
            defaults["policy.device"] = "cpu"
        if _flag(argv, "policy.path") is not None:
            defaults.pop("policy.type")
        argv += [f"--{k}={v}" for k, v in defaults.items() if _flag(argv, k) is None]
    root = _flag(argv, "dataset.root")
    facts["root"] = root
    if root and not resuming:
        if _flag(argv, "dataset.episodes") is None:
            argv.append(f"--dataset.episodes=[{','.join(map(str, split_episodes(Path(root), 'train')))}]")
        if epochs is None and _flag(argv, "steps") is None:
            epochs = "10"
        if epochs is not None:
            from lerobot.datasets import LeRobotDatasetMetadata

            meta = LeRobotDatasetMetadata(_flag(argv, "dataset.repo_id") or "local/dataset", root=root)
            episodes = json.loads(_flag(argv, "dataset.episodes"))
            n_frames = int(sum(meta.episodes["length"][e] for e in episodes))
            batch = int(_flag(argv, "batch_size") or 8)
            facts["steps_per_epoch"] = math.ceil(n_frames / batch)
            facts["epochs"] = float(epochs)
            argv.append(f"--steps={max(1, round(float(epochs) * facts['steps_per_epoch']))}")
    facts["val_every"] = int(val_every) if val_every else facts["steps_per_epoch"]
    return argv, facts


class CurveRecorder:
    """Wraps lerobot_train.update_policy / make_train_eval_datasets to log train and val MSE."""

    def __init__(self, facts: dict):
        self.facts, self.cfg, self.val_loader = facts, None, None
        self.step, self.train_mse, self.val = 0, [], []  # val: (step, (mse, no-change mse))

    def make_datasets(self, original):
        def wrapped(cfg):
            self.cfg = cfg
            train_ds, eval_ds = original(cfg)
            self._build_val(cfg, train_ds)
            return train_ds, eval_ds
        return wrapped

    def _build_val(self, cfg, train_ds):
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.factory import resolve_delta_timestamps

        root = cfg.dataset.root
        try:
            episodes = split_episodes(Path(root), "val") if root else []
        except ValueError:
            episodes = []
        if not episodes:
            logging.warning("deform-train: no 'val' split in meta/info.json: no validation curve")
            return
        val_ds = LeRobotDataset(cfg.dataset.repo_id, root=root, episodes=episodes,
                                delta_timestamps=resolve_delta_timestamps(cfg.policy, train_ds.meta),
                                video_backend=cfg.dataset.video_backend)
        self.val_loader = torch.utils.data.DataLoader(val_ds, batch_size=cfg.batch_size, shuffle=False,
                                                      num_workers=0)

    @torch.no_grad()
    def validate(self, policy) -> float:
        was_training = policy.training
        policy.eval()
        device = next(policy.parameters()).device
        total, total_copy, count = 0.0, 0.0, 0
        for batch in tqdm(self.val_loader, desc="val", leave=False):
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            _, info = policy.forward(batch)
            n = len(batch["index"])
            total, total_copy, count = total + info["mse"] * n, total_copy + info["copy_mse"] * n, count + n
        policy.train(was_training)
        return total / max(count, 1), total_copy / max(count, 1)

    def update_policy(self, original):
        def wrapped(train_metrics, policy, batch, *args, **kwargs):
            unwrapped = getattr(policy, "module", policy)
            if self.val_loader is not None and self.step == 0 and self._offset() == 0:  # epoch 0 (not on resume)
                self.val.append((0, self.validate(unwrapped)))
            out = original(train_metrics, policy, batch, *args, **kwargs)
            self.step += 1
            output = out[1] or {}
            self.train_mse.append(float(output.get("mse", train_metrics.loss.val)))
            every = self.facts.get("val_every") or 0
            last = self.cfg is not None and self.step + self._offset() == self.cfg.steps
            if self.val_loader is not None and ((every and self.step % every == 0) or last):
                self.val.append((self.step, self.validate(unwrapped)))
            return out
        return wrapped

    def _offset(self) -> int:
        return int(self.facts.get("start_step", 0))


def write_curves(out_dir: Path, rec: CurveRecorder) -> dict:
    spe = rec.facts.get("steps_per_epoch") or rec.facts.get("val_every") or max(len(rec.train_mse), 1)
    start = rec._offset()
    train = [{"epoch": (start + i + 1) / spe, "step": start + i + 1,
              "mse": sum(rec.train_mse[i + 1 - spe if i + 1 >= spe else 0 : i + 1]) / min(spe, i + 1)}
             for i in range(len(rec.train_mse)) if (i + 1) % spe == 0 or i + 1 == len(rec.train_mse)]
    val = [{"epoch": (start + s) / spe, "step": start + s, "mse": m, "copy_mse": c} for s, (m, c) in rec.val]
    path = out_dir / "curves.json"
    curves = {"steps_per_epoch": spe, "train": [], "val": [], "train_step_mse": []}
    if path.is_file() and start > 0:  # resumed: extend the earlier curves
        curves = json.loads(path.read_text())
    curves["train"] += train
    curves["val"] += val
    curves["train_step_mse"] += rec.train_mse
    curves["note"] = ("train: mean teacher-forced MSE of the training steps of each epoch; "
                      "val: MSE on the dataset's val split after each epoch (epoch 0 = before training); "
                      "copy_mse: the same MSE for predicting 'nothing changes' (z_{t+1} = z_t) in the "
                      "encoder's latents of that epoch, the baseline a useful model beats")
    path.write_text(json.dumps(curves, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, title in ((axes[0], "train", "Training MSE"), (axes[1], "val", "Validation MSE")):
        pts = curves[key]
        ax.plot([p["epoch"] for p in pts], [p["mse"] for p in pts], marker="o", label="model")
        if key == "val" and pts and "copy_mse" in pts[-1]:
            copy = [p for p in pts if "copy_mse" in p]
            ax.plot([p["epoch"] for p in copy], [p["copy_mse"] for p in copy], ls="--", color="grey",
                    label="no change (z_t+1 = z_t)")
            ax.legend()
        ax.set(xlabel="epoch", ylabel="MSE (latent)", title=title)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "loss_curves.png", dpi=120)
    plt.close(fig)
    return curves


def write_model_card(pretrained_dir: Path, cfg, curves: dict, facts: dict) -> Path:
    template = CARD_TEMPLATE.read_text() if CARD_TEMPLATE.is_file() else "# deform_wm\n\n{{config}}\n\n{{evaluation}}\n"
    p = cfg.policy
    final_train = curves["train"][-1]["mse"] if curves["train"] else float("nan")
    final_val = curves["val"][-1]["mse"] if curves["val"] else float("nan")
    final_copy = curves["val"][-1].get("copy_mse", float("nan")) if curves["val"] else float("nan")
    table = "\n".join(f"| `{k}` | `{v}` |" for k, v in [
        ("encoder", p.encoder), ("encoder_input_size", p.encoder_input_size), ("n_patches", p.n_patches),
        ("latent_dim", p.latent_dim), ("n_history", p.n_history), ("depth", p.depth), ("width", p.width),
        ("n_heads", p.n_heads), ("mlp_dim", p.mlp_dim),
        ("anti-collapse", f"patch reconstruction x {p.recon_weight}, VICReg var x {p.vc_var_weight} / cov x {p.vc_cov_weight}"),
        ("predict_delta", p.predict_delta), ("gripper_frame_actions", p.gripper_frame_actions),
        ("optimizer", f"AdamW lr {cfg.optimizer.lr}, {p.optimizer_schedule} schedule"),
        ("batch_size", cfg.batch_size), ("steps", cfg.steps), ("epochs", facts.get("epochs") or round(cfg.steps / curves["steps_per_epoch"], 2)),
        ("train_bf16", p.train_bf16), ("dataset", f"{cfg.dataset.repo_id} ({cfg.dataset.root})"),
        ("train episodes", len(cfg.dataset.episodes or [])),
        ("CEM", f"{p.cem_samples} samples x {p.cem_iterations} iterations, top-{p.cem_elites}, horizon {p.horizon}, "
                f"cost on {p.cem_cost_pool} x {p.cem_cost_pool} patch averages")])
    values = {"config": "| setting | value |\n|---|---|\n" + table, "final_train_mse": f"{final_train:.5f}",
              "final_val_mse": f"{final_val:.5f}", "final_val_copy_mse": f"{final_copy:.5f}", "encoder": p.encoder, "repo_id": str(cfg.dataset.repo_id),
              "steps": str(cfg.steps)}
    for key, value in values.items():
        template = template.replace("{{" + key + "}}", value)
    path = pretrained_dir / "README.md"
    path.write_text(template)
    return path


def main(argv: list[str] | None = None) -> None:
    from policies.cli import run_main

    run_main("deform-train", train_cli, sys.argv[1:] if argv is None else argv,
             interrupted="interrupted; resume from the last checkpoint with --config_path=OUTPUT_DIR/checkpoints/"
                         "last/pretrained_model/train_config.json --resume=true")


def train_cli(argv: list[str]) -> None:
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts import lerobot_train
    from lerobot.utils.import_utils import register_third_party_plugins

    from policies.cli import check_flags, flag_names, parse
    from policies.deform_wm.files import check_dataset_files

    if _flag(argv, "dataset.root") is not None:  # a broken file is named here, not deep inside LeRobot
        check_dataset_files(Path(_flag(argv, "dataset.root")))
    argv, facts = prepare_argv(argv)
    if _flag(argv, "config_path") is None:
        check_flags(argv, flag_names(TrainPipelineConfig, argv), extra=("config_path",))
    if _flag(argv, "policy.type") == "deform_wm" and _flag(argv, "policy.path") is None:
        # The policy's own checks first: through lerobot's parser a refusal in DeformWMConfig only
        # reads "Could not decode the value into any of the given types".
        from policies.deform_wm.configuration_deform_wm import DeformWMConfig

        lerobot_only = ("--policy.type=", "--policy.discover_packages_path=")
        parse(DeformWMConfig, ["--" + a[len("--policy."):] for a in argv
                               if a.startswith("--policy.") and not a.startswith(lerobot_only)])
    rec = CurveRecorder(facts)
    original_update, original_make = lerobot_train.update_policy, lerobot_train.make_train_eval_datasets
    lerobot_train.update_policy = rec.update_policy(original_update)
    lerobot_train.make_train_eval_datasets = rec.make_datasets(original_make)
    old_argv = sys.argv
    sys.argv = ["deform-train", *argv]
    try:
        register_third_party_plugins()
        if _flag(argv, "config_path") is not None and _flag(argv, "resume") == "true":
            step_file = Path(_flag(argv, "config_path")).parents[1] / "training_state" / "training_step.json"
            if step_file.is_file():
                facts["start_step"] = int(json.loads(step_file.read_text())["step"])
            old_out = json.loads(Path(_flag(argv, "config_path")).read_text()).get("output_dir")
            old_curves = Path(old_out or "") / "curves.json"
            if old_out and old_curves.is_file():  # keep validating at the earlier epoch boundaries
                spe = json.loads(old_curves.read_text()).get("steps_per_epoch")
                facts["steps_per_epoch"] = spe
                facts["val_every"] = facts["val_every"] or spe
        lerobot_train.train()
    finally:
        sys.argv = old_argv
        lerobot_train.update_policy, lerobot_train.make_train_eval_datasets = original_update, original_make
    cfg = rec.cfg
    if cfg is None:
        return
    out_dir = Path(cfg.output_dir)
    curves = write_curves(out_dir, rec)
    last = out_dir / "checkpoints" / "last" / "pretrained_model"
    if last.is_dir():
        card = write_model_card(last, cfg, curves, facts)
        logging.info(f"deform-train: wrote {out_dir / 'curves.json'}, {out_dir / 'loss_curves.png'}, {card}")


if __name__ == "__main__":
    main()
