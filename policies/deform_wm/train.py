"""deform-train: lerobot-train for the deform_wm policy, plus loss curves and a model card.

A thin layer over LeRobot's public configuration and entry point: it parses a
``TrainPipelineConfig`` subclass with LeRobot's own parser (same flags, ``--policy.path``,
``--config_path`` and plugins), turns it back into a plain ``TrainPipelineConfig`` and calls
``lerobot.scripts.lerobot_train.train`` with it. So the checkpoint layout, train_config.json and
the training loop are exactly lerobot-train's. Before training (``prepare``):
- defaults: ``--policy.type=deform_wm``, ``--num_workers=0`` (spawned workers oversubscribe
  2 cores: 5 s/step vs 1.3 s/step measured); the device is LeRobot's auto choice;
- ``--dataset.episodes`` = the ``train`` split of meta/info.json unless given;
- ``--epochs=N`` (default 10 when --steps is not given) sets ``--steps = N * ceil(train_frames / batch_size)``;
- ``--save_freq`` defaults to one epoch: the curves are computed from those checkpoints.
- ``--curves.max_frames`` (512) caps the frames of each split scored per checkpoint (evenly spaced;
  a dataset with deform-augment's copies has 8x the frames), ``--curves.enable=false`` skips the pass.
After training (``write_curves``, ``write_model_card``): the teacher-forced MSE of every saved
checkpoint on the ``train`` and ``val`` splits (and of the "nothing changes" predictor in the same
latents), epoch 0 being the policy initialised with the run's seed, into ``OUTPUT_DIR/curves.json``
and ``OUTPUT_DIR/loss_curves.png`` (the paper's Figures 2-3), and
``checkpoints/last/pretrained_model/README.md`` from ``cards/model_card.md`` (its
``{{evaluation}}`` placeholder is left for deform-eval). A resumed run
(``--config_path=.../train_config.json --resume=true``) adds its checkpoints to the curves.
"""

import dataclasses
import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig

from .action_prior import split_episodes
from .configuration_deform_wm import DeformWMConfig
from .precision import native_bf16, use_bf16

CARD_TEMPLATE = Path(__file__).resolve().parents[2] / "cards" / "model_card.md"
DEFAULT_EPOCHS = 10


@dataclass
class CurvesConfig:
    """The post-training pass over the saved checkpoints (curves.json, loss_curves.png)."""

    enable: bool = True
    # Frames of each split scored per checkpoint, evenly spaced over the split (None: all). The
    # pass costs one teacher-forced forward per frame and checkpoint: ~0.2 s per frame on 2 CPU
    # cores at 196 px, so all 1,200 frames of 50 episodes and their copies take ~4 min per checkpoint.
    max_frames: int | None = 512

    def validate(self) -> None:
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"--curves.max_frames={self.max_frames}: expected >= 1 (or None: all frames)")


@dataclass
class DeformTrainConfig(TrainPipelineConfig):
    """lerobot-train's configuration with deform-train's defaults, plus --epochs and --curves.*."""

    policy: DeformWMConfig | None = field(default_factory=DeformWMConfig)
    num_workers: int = 0
    steps: int | None = None  # None: from --epochs
    epochs: float | None = None  # None: DEFAULT_EPOCHS unless --steps is given
    save_freq: int | None = None  # None: one checkpoint per epoch (the curves are computed from them)
    curves: CurvesConfig = field(default_factory=CurvesConfig)  # deform-train's own; not in train_config.json

    @classmethod
    def from_pretrained(cls, *args, cli_args: list[str] = (), **kwargs) -> "DeformTrainConfig":
        """--config_path (resume): the run's train_config.json, read exactly as lerobot-train reads
        it; the --curves.* flags (not lerobot-train's) apply to this run's pass."""
        import draccus

        own = [a for a in cli_args if a.startswith("--curves.")]
        plain = TrainPipelineConfig.from_pretrained(*args, cli_args=[a for a in cli_args if a not in own], **kwargs)
        cfg = cls(**{f.name: getattr(plain, f.name) for f in dataclasses.fields(TrainPipelineConfig) if f.init})
        cfg.curves = draccus.parse(config_class=CurvesConfig, args=["--" + a[len("--curves."):] for a in own])
        return cfg

    def lerobot_config(self) -> TrainPipelineConfig:
        """The same settings as the plain TrainPipelineConfig lerobot-train runs on (and saves)."""
        return TrainPipelineConfig(**{f.name: getattr(self, f.name)
                                      for f in dataclasses.fields(TrainPipelineConfig) if f.init})


def steps_per_epoch(cfg: TrainPipelineConfig) -> int:
    from lerobot.datasets import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root)
    episodes = cfg.dataset.episodes if cfg.dataset.episodes is not None else range(meta.total_episodes)
    return math.ceil(int(sum(meta.episodes["length"][e] for e in episodes)) / cfg.batch_size)


def prepare(cfg: DeformTrainConfig) -> tuple[TrainPipelineConfig, dict]:
    """Epochs -> steps, the train split, one checkpoint per epoch; returns (lerobot's config, run facts)."""
    facts = {"epochs": None, "steps_per_epoch": None}
    cfg.curves.validate()
    if cfg.resume:  # everything comes from the run's train_config.json
        return cfg.lerobot_config(), facts
    if cfg.epochs is not None and cfg.steps is not None:
        raise ValueError(f"--epochs={cfg.epochs} and --steps={cfg.steps}: give one of them")
    if cfg.dataset.root is None:
        if cfg.steps is None or cfg.save_freq is None:
            raise ValueError("--dataset.root is not set: give --steps and --save_freq (epochs need the local dataset)")
    else:
        if cfg.dataset.episodes is None:
            cfg.dataset.episodes = split_episodes(Path(cfg.dataset.root), "train")
        facts["steps_per_epoch"] = steps_per_epoch(cfg)
        if cfg.steps is None:
            facts["epochs"] = float(cfg.epochs if cfg.epochs is not None else DEFAULT_EPOCHS)
            if not facts["epochs"] > 0:
                raise ValueError(f"--epochs={cfg.epochs}: expected > 0")
            cfg.steps = max(1, round(facts["epochs"] * facts["steps_per_epoch"]))
        if cfg.save_freq is None:
            cfg.save_freq = facts["steps_per_epoch"]
    return cfg.lerobot_config(), facts


# ---- curves from the saved checkpoints -------------------------------------------------------------
def cached_batches(cfg: TrainPipelineConfig, policy_cfg, episodes: list[int], max_frames: int | None) -> list[dict]:
    """The split's training windows (at most max_frames, evenly spaced), decoded once for all checkpoints."""
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps

    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root)
    ds = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, episodes=episodes,
                        delta_timestamps=resolve_delta_timestamps(policy_cfg, meta),
                        video_backend=cfg.dataset.video_backend)
    if max_frames is not None and len(ds) > max_frames:
        ds = torch.utils.data.Subset(ds, sorted({round(i) for i in torch.linspace(0, len(ds) - 1, max_frames).tolist()}))
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, shuffle=False, num_workers=0)
    return list(tqdm(loader, desc="decoding curve data", leave=False))


@torch.no_grad()
def teacher_forced_mse(policy, batches: list[dict]) -> tuple[float, float]:
    """Frame-weighted (model MSE, no-change MSE) over the batches."""
    policy.eval()
    device = next(policy.parameters()).device
    total, total_copy, count = 0.0, 0.0, 0
    for batch in batches:
        batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        _, info = policy.forward(batch)
        n = len(batch["index"])
        total, total_copy, count = total + info["mse"] * n, total_copy + info["copy_mse"] * n, count + n
    return total / max(count, 1), total_copy / max(count, 1)


def initial_policy(cfg: TrainPipelineConfig):
    """The policy as lerobot-train initialises it (its seed, its factory; --policy.path: those
    weights): epoch 0 of the curves."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from lerobot.utils.random_utils import set_seed

    if cfg.seed is not None:
        set_seed(cfg.seed)
    return make_policy(cfg.policy, ds_meta=LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root))


def checkpoint_curves(cfg: TrainPipelineConfig, spe: int, curves_cfg: CurvesConfig) -> dict:
    from .modeling_deform_wm import DeformWMPolicy

    out_dir = Path(cfg.output_dir)
    ckpts = sorted((p for p in (out_dir / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    train_eps = list(cfg.dataset.episodes) if cfg.dataset.episodes is not None else None
    try:
        val_eps = split_episodes(Path(cfg.dataset.root), "val") if cfg.dataset.root else []
    except KeyError:
        val_eps = []
    if not val_eps:
        logging.warning("deform-train: no 'val' split in meta/info.json: no validation curve")
    splits = {"train": cached_batches(cfg, cfg.policy, train_eps, curves_cfg.max_frames)}
    if val_eps:
        splits["val"] = cached_batches(cfg, cfg.policy, val_eps, curves_cfg.max_frames)
    frames = {split: sum(len(b["index"]) for b in batches) for split, batches in splits.items()}
    curves = {"steps_per_epoch": spe, "train": [], "val": [], "max_frames": curves_cfg.max_frames}
    models = [(int(c.name), c / "pretrained_model") for c in ckpts]
    old = out_dir / "curves.json"
    if cfg.resume and old.is_file():  # the policy before training is gone: keep the first run's epoch 0
        earlier = json.loads(old.read_text())
        for split in splits:
            curves[split] = [p for p in earlier.get(split, []) if p["step"] == 0]
    elif not cfg.resume:
        models.insert(0, (0, None))
    for step, path in tqdm(models, desc="curves: checkpoints", unit="ckpt"):
        policy = initial_policy(cfg) if path is None else DeformWMPolicy.from_pretrained(path)
        policy.to(cfg.policy.device)
        for split, batches in splits.items():
            mse, copy = teacher_forced_mse(policy, batches)
            curves[split].append({"epoch": step / spe, "step": step, "mse": mse, "copy_mse": copy,
                                  "frames": frames[split]})
    curves["note"] = ("teacher-forced MSE of the policy saved at each step (epoch 0: initialised with the run's "
                      "seed, before training) on the dataset's train and val splits; copy_mse: the same MSE for "
                      "predicting 'nothing changes' (z_{t+1} = z_t) in that policy's latents, the baseline a "
                      "useful model beats; frames: how many of the split's frames that point scored (evenly spaced, "
                      "at most max_frames)")
    return curves


def write_curves(out_dir: Path, curves: dict) -> dict:
    (out_dir / "curves.json").write_text(json.dumps(curves, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, title in ((axes[0], "train", "Training MSE"), (axes[1], "val", "Validation MSE")):
        pts = curves[key]
        ax.plot([p["epoch"] for p in pts], [p["mse"] for p in pts], marker="o", label="model")
        if pts:
            ax.plot([p["epoch"] for p in pts], [p["copy_mse"] for p in pts], ls="--", color="grey",
                    label="no change (z_t+1 = z_t)")
            ax.legend()
        ax.set(xlabel="epoch", ylabel="MSE (latent)", title=title)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "loss_curves.png", dpi=120)
    plt.close(fig)
    return curves


def curve_frames(curves: dict) -> str:
    points = {split: curves[split][-1] for split in ("train", "val") if curves[split]}
    if not points:
        return "not computed: `--curves.enable=false`"
    scored = " and ".join(f"{p['frames']} {split} frames" if "frames" in p else f"all {split} frames"
                          for split, p in points.items())
    cap = curves.get("max_frames")
    return f"the last checkpoint scored on {scored}" + (f", at most {cap} per split, evenly spaced" if cap else "")


def write_model_card(pretrained_dir: Path, cfg, curves: dict, facts: dict) -> Path:
    template = CARD_TEMPLATE.read_text() if CARD_TEMPLATE.is_file() else "# deform_wm\n\n{{config}}\n\n{{evaluation}}\n"
    p = cfg.policy

    def last(split: str, key: str) -> str:  # no points: the pass was skipped (or no val split)
        return f"{curves[split][-1][key]:.5f}" if curves[split] else "not computed"
    device = p.device or "cpu"
    precision = (f"{p.train_bf16}: {'bf16' if use_bf16(device, p.train_bf16, 'train_bf16') else 'fp32'} "
                 f"on {native_bf16(device)[1]}")
    table = "\n".join(f"| `{k}` | `{v}` |" for k, v in [
        ("encoder", p.encoder), ("encoder_input_size", p.encoder_input_size), ("n_patches", p.n_patches),
        ("latent_dim", p.latent_dim), ("n_history", p.n_history), ("depth", p.depth), ("width", p.width),
        ("n_heads", p.n_heads), ("mlp_dim", p.mlp_dim),
        ("anti-collapse", f"patch reconstruction x {p.recon_weight}, VICReg var x {p.vc_var_weight} / cov x {p.vc_cov_weight}"),
        ("predict_delta", p.predict_delta), ("gripper_frame_actions", p.gripper_frame_actions),
        ("multistep_weight", p.multistep_weight), ("dynamics_input_noise", p.dynamics_input_noise),
        ("ensemble_size", p.ensemble_size),
        ("uncertainty_head", p.uncertainty_head if not p.uncertainty_only
         else f"{p.uncertainty_head}, fitted alone to {p.pretrained_path} (uncertainty_only)"),
        ("optimizer", f"AdamW lr {cfg.optimizer.lr}, {p.optimizer_schedule} schedule"),
        ("batch_size", cfg.batch_size), ("steps", cfg.steps), ("epochs", facts.get("epochs") or round(cfg.steps / curves["steps_per_epoch"], 2)),
        ("train_bf16", precision), ("dataset", f"{cfg.dataset.repo_id} ({cfg.dataset.root})"),
        ("train episodes", len(cfg.dataset.episodes or [])),
        ("CEM", f"{p.cem_samples} samples x {p.cem_iterations} iterations, top-{p.cem_elites}, horizon {p.horizon}, "
                + (f"the best {p.kept_elites()} elites kept, " if p.kept_elites() else "")
                + f"{p.cem_cost_space} cost on {p.cem_cost_pool} x {p.cem_cost_pool} patch averages"
                + (f" and {p.cem_cost_levels - 1} coarser levels" if p.cem_cost_levels > 1 else "")
                + (f", plus {p.cem_disagreement_weight} x the members' variance" if p.ensemble_size > 1 else "")
                + (f", plus {p.cem_uncertainty_weight} x the predicted variance" if p.cem_uncertainty_weight > 0 else "")
                + (f", first the {len(p.cem_prior_actions or [])} training grip sequences" if p.cem_prior else ""))])
    values = {"config": "| setting | value |\n|---|---|\n" + table, "final_train_mse": last("train", "mse"),
              "final_val_mse": last("val", "mse"), "final_val_copy_mse": last("val", "copy_mse"), "encoder": p.encoder, "repo_id": str(cfg.dataset.repo_id),
              "steps": str(cfg.steps), "curve_frames": curve_frames(curves)}
    for key, value in values.items():
        template = template.replace("{{" + key + "}}", value)
    path = pretrained_dir / "README.md"
    path.write_text(template)
    return path


def run(cfg: DeformTrainConfig) -> dict:
    """Pre-step, lerobot-train itself, post-step; returns the curves."""
    from lerobot.scripts import lerobot_train

    train_cfg, facts = prepare(cfg)
    lerobot_train.train(train_cfg)
    out_dir = Path(train_cfg.output_dir)
    spe = facts["steps_per_epoch"] or (steps_per_epoch(train_cfg) if train_cfg.dataset.root else train_cfg.save_freq)
    last = out_dir / "checkpoints" / "last" / "pretrained_model"
    if cfg.curves.enable:
        curves = write_curves(out_dir, checkpoint_curves(train_cfg, spe, cfg.curves))
        wrote = f"{out_dir / 'curves.json'}, {out_dir / 'loss_curves.png'}, "
    else:
        curves, wrote = {"steps_per_epoch": spe, "train": [], "val": []}, ""
        logging.info(f"deform-train: --curves.enable=false: no curves pass ({out_dir / 'curves.json'} not written "
                     f"or updated)")
    card = write_model_card(last, train_cfg, curves, facts)
    logging.info(f"deform-train: wrote {wrote}{card}")
    return curves


@parser.wrap()
def parse_config(cfg: DeformTrainConfig) -> DeformTrainConfig:
    """LeRobot's own parser (plugins, --policy.path, --config_path) on sys.argv."""
    return cfg


def main(argv: list[str] | None = None) -> None:
    from policies.cli import run_main

    run_main("deform-train", train_cli, sys.argv[1:] if argv is None else argv,
             interrupted="interrupted; resume from the last checkpoint with --config_path=OUTPUT_DIR/checkpoints/"
                         "last/pretrained_model/train_config.json --resume=true")


def _flag(argv: list[str], name: str) -> str | None:
    return next((a.split("=", 1)[1] for a in reversed(argv) if a.startswith(f"--{name}=")), None)


def train_cli(argv: list[str]) -> None:
    """Checks that name the problem before LeRobot's parser and loader would bury it, then run."""
    from lerobot.utils.import_utils import register_third_party_plugins

    from policies.cli import check_flags, flag_names, parse
    from policies.deform_wm.files import check_dataset_files

    if _flag(argv, "dataset.root") is not None:  # a broken file is named here, not deep inside LeRobot
        check_dataset_files(Path(_flag(argv, "dataset.root")))
    if _flag(argv, "config_path") is None:
        check_flags(argv, flag_names(DeformTrainConfig, argv), extra=("config_path",))
    if _flag(argv, "policy.type") in (None, "deform_wm") and _flag(argv, "policy.path") is None:
        # The policy's own checks first: through lerobot's parser a refusal in DeformWMConfig only
        # reads "Could not decode the value into any of the given types".
        from policies.deform_wm.configuration_deform_wm import DeformWMConfig

        lerobot_only = ("--policy.type=", "--policy.discover_packages_path=")
        parse(DeformWMConfig, ["--" + a[len("--policy."):] for a in argv
                               if a.startswith("--policy.") and not a.startswith(lerobot_only)])
    register_third_party_plugins()
    old_argv, sys.argv = sys.argv, ["deform-train", *argv]
    try:
        run(parse_config())
    finally:
        sys.argv = old_argv


if __name__ == "__main__":
    main()
