"""DeformWMPolicy: a ViT latent world model of plasticine grips that plans with CEM.

Training (``forward``, used by lerobot-train): frames t-H+1..t+1 and actions t-H+1..t are
encoded to patch latents; the frame-causal dynamics predicts frame i+1 at every history
position i (teacher forcing); the loss is the MSE to the encoded frames, masked where the
input frame, its action or the target is padding (``*_is_pad``), plus, for the learned
encoder, a linear patch-reconstruction loss that makes a constant embedding costly (by default;
VICReg variance/covariance terms are the alternative, off unless their weights are set).

Inference API (what eval/ calls; images are uint8 numpy (B, 224, 224, 3), uint8 torch
(B, H, W, 3) / (B, 3, H, W), or float torch (B, 3, H, W) in [0, 1]; one image without the
batch axis is accepted too):

    policy = DeformWMPolicy.from_pretrained("OUT/checkpoints/last/pretrained_model")
    actions, info = policy.plan(current_images, goal_images, horizon=None)
        # actions: float32 numpy (B, T, 4) in dataset units (x, y, z in m, r in rad)
        # info: "cem_costs" numpy (B, iterations) best-elite latent cost per CEM iteration,
        #       "final_cost" numpy (B,) latent cost of the returned plan, "plan_time_s" float
        # keywords for a replan: history_images (B, k, ...), history_actions (B, k, 4), init_actions (B, T, 4);
        # progress="..." shows CEM's iterations and the gradient steps as tqdm bars
    z = policy.encode(images)                       # (B, N, D) patch latents, no grad
    z_pred = policy.rollout(z_or_images, actions)   # (B, T, N, D); actions in dataset units
    policy.select_action(batch) -> (B, 4)           # batch: "observation.images.top" and
                                                    # "observation.images.goal", (B, 3, H, W)
    policy.predict_action_chunk(batch) -> (B, T, 4) # all T planned grips, dataset units
    policy.reset()                                  # clears history, action queue, warm start

Dataset units are produced here, exactly once: the policy holds the dataset's action
min/max as buffers and the processors are IDENTITY, so do NOT unnormalise again.
select_action keeps its own history of observed frames and executed grips (n_history), so
planning uses the same history the model was trained with; a fresh episode is padded the
way LeRobot pads training windows (padded frames are invisible to the attention).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import OrderedDict, deque
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION

from .action_prior import grip_windows
from .configuration_deform_wm import DeformWMConfig
from .dynamics import LatentDynamics
from .encoders import build_encoder, load_dinov2_weights
from .files import saved_tensor_names
from .planner import cem_plan
from .precision import autocast
from .simulator_meta import (CHECKPOINT_SIM_FILE, DATASET_SIM_FILE, cell_centres_world, check_camera,
                             read_simulator_meta, write_simulator_meta)


# config fields added after checkpoints were first saved -> the value those checkpoints behave as
LEGACY_DEFAULTS = {"temporal_anchor": "last", "cem_prior": False, "cem_keep_elites": 0, "cem_grad_steps": 0}


def embedding_std(z: Tensor) -> Tensor:
    """Collapse metric: per-dimension std over all tokens of a batch, (D,)."""
    return z.reshape(-1, z.shape[-1]).float().std(dim=0)


def vicreg_terms(z: Tensor, std_target: float) -> tuple[Tensor, Tensor]:
    """Variance hinge and off-diagonal covariance of tokens (M, D) (Bardes et al., VICReg)."""
    z = z.float() - z.float().mean(dim=0)
    std = torch.sqrt(z.var(dim=0) + 1e-4)
    var_loss = F.relu(std_target - std).mean()
    cov = (z.T @ z) / max(z.shape[0] - 1, 1)
    off_diag = cov - torch.diag(torch.diag(cov))
    return var_loss, off_diag.pow(2).sum() / z.shape[1]


class DeformWMPolicy(PreTrainedPolicy):
    config_class = DeformWMConfig
    name = "deform_wm"
    _loading_checkpoint = False  # from_pretrained: the checkpoint carries the encoder weights

    def __init__(self, config: DeformWMConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        if config.input_features:
            config.validate_features()
        self.config = config
        # The training data's simulator settings; saved beside the weights (deform_sim.json).
        self.simulator_meta = self._adopt_dataset_geometry(config, dataset_meta) if dataset_meta is not None else None
        if config.cem_prior and config.cem_prior_actions is None and getattr(dataset_meta, "root", None) is not None:
            config.cem_prior_actions = grip_windows(dataset_meta.root, None, config.horizon, config.cem_prior_copies)
        if config.gripper_frame_actions and config.camera_view_size is None:
            raise ValueError("policy.camera_view_size is not set: build the policy from a deform-export dataset "
                             f"(its {DATASET_SIM_FILE} has the camera geometry) or pass --policy.camera_view_size=M")
        self.encoder = build_encoder(config)
        if config.encoder == "dinov2" and not (config.encoder_random_init or type(self)._loading_checkpoint):
            load_dinov2_weights(self.encoder, config.encoder_weights)
        def make_dynamics() -> LatentDynamics:
            return LatentDynamics(
                config.latent_dim, config.n_patches, config.n_history, len(config.action_low), config.width,
                config.depth, config.n_heads, config.mlp_dim, config.action_embed_hidden, config.dropout,
                config.predict_delta, 3 if config.gripper_frame_actions else 0, config.temporal_anchor == "first",
                config.uncertainty_head)

        self.dynamics = make_dynamics()
        centres = cell_centres_world(config.camera_view_size or 0.0, config.patches_per_side)
        self.register_buffer("patch_xy", torch.from_numpy(centres).float(), persistent=False)
        # Training-only linear patch decoder of the learned encoder (policy.recon_weight).
        self.patch_decoder = None
        if config.encoder == "learned" and config.recon_weight > 0:
            self.patch_decoder = nn.Linear(config.latent_dim, 3 * config.patch_size**2)
        # Ensemble members 1..K-1 (member 0 is self.dynamics, so K = 1 checkpoints are unchanged).
        self.extra_dynamics = nn.ModuleList(make_dynamics() for _ in range(config.ensemble_size - 1))
        low, high = torch.tensor(config.action_low), torch.tensor(config.action_high)
        if dataset_stats is not None and ACTION in dataset_stats:
            low = torch.as_tensor(np.asarray(dataset_stats[ACTION]["min"]), dtype=torch.float32).flatten()
            high = torch.as_tensor(np.asarray(dataset_stats[ACTION]["max"]), dtype=torch.float32).flatten()
        self.register_buffer("action_low", low.float())
        self.register_buffer("action_high", high.float())
        if config.uncertainty_only:  # fit the variance heads of a trained model: nothing else moves
            for name, param in self.named_parameters():
                param.requires_grad_(".logvar_head." in name)
        self._feature_cache: OrderedDict[bytes, Tensor] = OrderedDict()
        self.reset()

    @staticmethod
    def _adopt_dataset_geometry(config: DeformWMConfig, dataset_meta) -> dict | None:
        """Camera geometry from the dataset's meta/deform_sim.json into the config (a flag that
        contradicts it is an error); returns the file's settings for the checkpoint."""
        root = getattr(dataset_meta, "root", None)
        meta = read_simulator_meta(root) if root is not None else None
        if meta is None:
            if config.camera_view_size is None and config.gripper_frame_actions:
                raise ValueError(f"dataset {root}: no {DATASET_SIM_FILE} (the camera geometry of its images); "
                                 f"re-export it with deform-export or pass --policy.camera_view_size=M")
            return None
        where, camera = meta["_path"], meta["camera"]
        check_camera(camera, where)
        if config.camera_view_size is not None and not np.isclose(config.camera_view_size, camera["view_size"]):
            raise ValueError(f"--policy.camera_view_size={config.camera_view_size} contradicts {where} "
                             f"(camera.view_size={camera['view_size']}): drop the flag")
        feat = config.input_features.get(config.image_key)
        if feat is not None and int(feat.shape[-1]) != int(camera["image_size"]):
            raise ValueError(f"{where}: camera.image_size={camera['image_size']} but the dataset's "
                             f"{config.image_key} is {tuple(feat.shape)}")
        config.camera_view_size = float(camera["view_size"])
        return meta

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, strict: bool = True, **kwargs):
        """LeRobot's loader, but strict (a missing tensor is an error, not a log line) and
        without reading ``encoder_weights``: a checkpoint already holds the DINOv2 weights.
        Also reads the checkpoint's deform_sim.json (its training data's simulator)."""
        config_file = Path(pretrained_name_or_path) / "config.json"
        saved = json.loads(config_file.read_text()) if config_file.is_file() else None
        # Fields a checkpoint saved before they existed must not take today's default (also when
        # make_policy passes the config): it was trained last-anchored, holds no prior, and planned
        # with classic CEM.
        legacy = {} if saved is None else {k: v for k, v in LEGACY_DEFAULTS.items() if k not in saved}
        if saved is not None and kwargs.get("config") is None:
            kwargs["config"] = DeformWMConfig.from_pretrained(pretrained_name_or_path)
        config = kwargs.get("config")
        for key, value in legacy.items():
            setattr(config, key, value)
        saved_keys = saved_tensor_names(Path(pretrained_name_or_path) / "model.safetensors")
        fitting_head = (config is not None and config.uncertainty_head and saved_keys is not None
                        and not any(".logvar_head." in k for k in saved_keys))
        if fitting_head and not config.uncertainty_only:
            raise ValueError(f"{pretrained_name_or_path}: policy.uncertainty_head=true but the checkpoint has no "
                             f"uncertainty head: fit one first (deform-train --policy.path={pretrained_name_or_path} "
                             "--policy.uncertainty_head=true --policy.uncertainty_only=true)")
        cls._loading_checkpoint = True
        try:  # a head being fitted starts fresh; every other tensor must be in the file
            policy = super().from_pretrained(pretrained_name_or_path, strict=strict and not fitting_head, **kwargs)
        finally:
            cls._loading_checkpoint = False
        if fitting_head:
            expected = set(policy.state_dict())
            missing = sorted(k for k in expected - set(saved_keys) if ".logvar_head." not in k)
            unexpected = sorted(set(saved_keys) - expected)
            if missing or unexpected:
                raise ValueError(f"{pretrained_name_or_path}/model.safetensors: missing tensors {missing[:5]}, "
                                 f"unexpected {unexpected[:5]} (only the uncertainty head may be missing)")
        if policy.simulator_meta is None and Path(pretrained_name_or_path).is_dir():
            policy.simulator_meta = read_simulator_meta(Path(pretrained_name_or_path) / CHECKPOINT_SIM_FILE)
        return policy

    def _save_pretrained(self, save_directory: Path, *args, **kwargs) -> None:
        """LeRobot's save hook (every checkpoint of lerobot-train goes through it), plus deform_sim.json.
        A head fitted alone is saved as a whole model (uncertainty_only false), so fine-tuning the
        checkpoint later trains every tensor again; train_config.json keeps the run's own setting."""
        fitting, self.config.uncertainty_only = self.config.uncertainty_only, False
        try:
            super()._save_pretrained(save_directory, *args, **kwargs)
        finally:
            self.config.uncertainty_only = fitting
        if self.simulator_meta is not None:
            write_simulator_meta(self.simulator_meta, Path(save_directory))

    def get_optim_params(self):
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self):
        h = self.config.n_history
        self._z_history: deque[Tensor] = deque(maxlen=h)
        self._a_history: deque[Tensor] = deque(maxlen=max(h - 1, 1))
        self._action_queue: deque[Tensor] = deque()
        self._warm_mean: Tensor | None = None

    # ---- units ---------------------------------------------------------------------
    def normalize_actions(self, a: Tensor) -> Tensor:
        span = (self.action_high - self.action_low).clamp_min(1e-8)
        return 2 * (a - self.action_low) / span - 1

    def unnormalize_actions(self, a: Tensor) -> Tensor:
        a = (a.clamp(-1, 1) + 1) / 2 * (self.action_high - self.action_low) + self.action_low
        return torch.minimum(torch.maximum(a, self.action_low), self.action_high)  # no float overshoot

    def grip_features(self, a: Tensor) -> Tensor:
        """Normalised grips (B, F, 4) -> every patch centre in the gripper's frame (B, F, N, 3):
        along and across the finger axis, in units of the action range's half-width, and the
        normalised depth. r and r + pi give the same features up to the sign of "along"."""
        world = self.unnormalize_actions(a)
        rel = self.patch_xy - world[..., None, :2]  # (B, F, N, 2)
        axis = torch.stack([torch.cos(world[..., 3]), torch.sin(world[..., 3])], dim=-1)[..., None, :]
        along = (rel * axis).sum(-1)
        across = rel[..., 1] * axis[..., 0] - rel[..., 0] * axis[..., 1]
        scale = ((self.action_high[:2] - self.action_low[:2]).max() / 2).clamp_min(1e-6)
        depth = a[..., None, 2].expand_as(along)
        return torch.stack([along / scale, across / scale, depth], dim=-1)

    @property
    def members(self) -> list[LatentDynamics]:
        return [self.dynamics, *self.extra_dynamics]

    def predict_next(self, z: Tensor, a: Tensor, frame_valid: Tensor | None = None, member: int = 0,
                     with_logvar: bool = False):
        """Ensemble member ``member``'s dynamics on latents (B, F, N, D) and normalised grips (B, F, 4)
        (and the predicted log-variances, with ``with_logvar``)."""
        return self.members[member](z, a, frame_valid, self._dynamics_grip_features(a), with_logvar)

    def _dynamics_grip_features(self, a: Tensor) -> Tensor | None:
        return self.grip_features(a) if self.config.gripper_frame_actions else None

    def open_loop(self, z: Tensor, a: Tensor, valid: Tensor, member: int = 0) -> tuple[Tensor, Tensor]:
        """Teacher-forced and open-loop predictions of a training window: z (B, h, N, D) input frames,
        a (B, h, A), valid (B, h) real input frame and action. Open loop, every frame after the first
        real one is replaced by the model's own prediction of it; frame-causal attention makes output
        i depend on inputs <= i only, so pass i fixes position i and h passes give all of them."""
        teacher = zs = None
        for i in range(z.shape[1]):
            pred = self.predict_next(z if zs is None else zs, a, valid, member)
            teacher = pred if teacher is None else teacher
            if i + 1 < z.shape[1]:
                src = z if zs is None else zs
                fed = torch.where(valid[:, i, None, None], pred[:, i], src[:, i + 1])
                zs = torch.cat([src[:, : i + 1], fed[:, None], src[:, i + 2 :]], dim=1)
        return teacher, pred

    @property
    def device(self) -> torch.device:
        return self.action_low.device

    def to_image_tensor(self, images) -> Tensor:
        """Any supported image batch -> float (B, 3, H, W) in [0, 1] on the policy's device."""
        x = torch.from_numpy(np.ascontiguousarray(images)) if isinstance(images, np.ndarray) else images
        if not isinstance(x, Tensor):
            raise TypeError(f"images: expected numpy array or torch tensor, got {type(images).__name__}")
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4:
            raise ValueError(f"images: expected (B, H, W, 3) or (B, 3, H, W), got shape {tuple(x.shape)}")
        if x.shape[1] != 3 and x.shape[-1] == 3:
            x = x.permute(0, 3, 1, 2)
        x = x.to(self.device)
        return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()

    # ---- encoding --------------------------------------------------------------------
    def encode_frames(self, images: Tensor) -> Tensor:
        """(M, 3, H, W) in [0, 1] -> (M, N, D). Frozen encoders go through a per-frame cache."""
        if self.config.encoder == "learned":
            return self.encoder(images)
        keys = [hashlib.blake2b(f.mul(255).round().to(torch.uint8).cpu().numpy().tobytes(),
                                digest_size=16).digest() + bytes(str(tuple(f.shape)), "ascii")
                for f in images]
        todo = [i for i, k in enumerate(keys) if k not in self._feature_cache]
        if todo:
            with torch.no_grad(), autocast(images.device, self.config.plan_bf16, "plan_bf16"):
                fresh = self.encoder(images[todo]).float()
            for i, z in zip(todo, fresh, strict=True):
                self._feature_cache[keys[i]] = z
            while len(self._feature_cache) > self.config.feature_cache_size:
                self._feature_cache.popitem(last=False)
        return torch.stack([self._feature_cache[k] for k in keys])

    @torch.no_grad()
    def encode(self, images) -> Tensor:
        return self.encode_frames(self.to_image_tensor(images)).float()

    # ---- training --------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg = self.config
        frames = batch[cfg.image_key]  # (B, H+1, 3, h, w)
        b, f1 = frames.shape[:2]
        h = f1 - 1
        frame_pad = batch.get(f"{cfg.image_key}_is_pad", torch.zeros(b, f1, dtype=torch.bool, device=frames.device))
        action_pad = batch.get(f"{ACTION}_is_pad", torch.zeros(b, h, dtype=torch.bool, device=frames.device))
        actions = self.normalize_actions(batch[ACTION].float())
        with autocast(frames.device, cfg.train_bf16, "train_bf16"):
            if self.patch_decoder is not None:  # the patches are also the reconstruction target
                patches = self.encoder.patches(frames.flatten(0, 1))
                z = self.encoder.embed(patches)
            else:
                z = self.encode_frames(frames.flatten(0, 1))
            z = z.reshape(b, f1, cfg.n_patches, -1)
            valid_in = ~frame_pad[:, :h] & ~action_pad
            z_in = z[:, :h]
            if self.training and cfg.dynamics_input_noise > 0:  # not on the first real frame: a rollout's is real
                after_first = ((~frame_pad[:, :h]).cumsum(1) > 1)[:, :, None, None]
                z_in = z_in + torch.randn_like(z_in) * cfg.dynamics_input_noise * after_first
            preds, open_preds, logvars = [], [], []
            for m in range(cfg.ensemble_size):
                if cfg.multistep_weight > 0:
                    teacher, open_loop = self.open_loop(z_in, actions, valid_in, m)
                    open_preds.append(open_loop)
                    if cfg.uncertainty_head:
                        logvars.append(self.predict_next(z_in, actions, valid_in, m, with_logvar=True)[1])
                elif cfg.uncertainty_head:
                    teacher, logvar = self.predict_next(z_in, actions, valid_in, m, with_logvar=True)
                    logvars.append(logvar)
                else:
                    teacher = self.predict_next(z_in, actions, valid_in, m)
                preds.append(teacher)
        valid = (valid_in & ~frame_pad[:, 1:]).float()  # (B, H): input, action and target real

        def masked_mse(pred: Tensor) -> tuple[Tensor, Tensor]:
            err = (pred.float() - z[:, 1:].float()).pow(2).mean(dim=(2, 3))
            return (err * valid).sum(1) / valid.sum(1).clamp_min(1), (err * valid).sum() / valid.sum().clamp_min(1)

        per_member = [masked_mse(p) for p in preds]  # the ensemble's loss: the members' mean
        per_sample = torch.stack([p for p, _ in per_member]).mean(0)
        mse = torch.stack([m for _, m in per_member]).mean(0)
        # the "nothing changes" predictor z_{i+1} = z_i: a model that does not beat it learned no dynamics
        copy_err = (z[:, :h].float() - z[:, 1:].float()).detach().pow(2).mean(dim=(2, 3))
        copy_mse = (copy_err * valid).sum() / valid.sum().clamp_min(1)
        real_tokens = z[~frame_pad].float()  # (M, N, D) unpadded frames
        std = embedding_std(real_tokens.detach())
        info = {"mse": mse.item(), "copy_mse": copy_mse.item(), "embed_std": std.mean().item(), "embed_std_min": std.min().item()}
        extra = 0.0
        if open_preds:
            per_open = [masked_mse(p) for p in open_preds]
            open_mse = torch.stack([m for _, m in per_open]).mean(0)
            mse = mse + cfg.multistep_weight * open_mse  # info["mse"] stays the teacher-forced one
            per_sample = per_sample + cfg.multistep_weight * torch.stack([p for p, _ in per_open]).mean(0)
            info["open_loop_mse"] = open_mse.item()
        if cfg.encoder == "learned":
            var_loss, cov_loss = vicreg_terms(real_tokens.reshape(-1, real_tokens.shape[-1]), cfg.vc_std_target)
            extra = cfg.vc_var_weight * var_loss + cfg.vc_cov_weight * cov_loss
            info |= {"vc_var": var_loss.item(), "vc_cov": cov_loss.item()}
            if self.patch_decoder is not None:
                target = patches[~frame_pad.flatten()].float()  # same rows, same order as real_tokens
                recon = (self.patch_decoder(real_tokens) - target).pow(2).mean()
                extra = extra + cfg.recon_weight * recon
                info["recon"] = recon.item()
        if logvars:  # Gaussian NLL of the mean's error; mean, target and features detached
            err = torch.stack([(p.float() - z[:, 1:].float()).detach().pow(2) for p in preds])
            lv = torch.stack(logvars).float()
            nll = 0.5 * (lv + err * torch.exp(-lv)).mean(dim=(0, 3, 4))  # (B, H)
            nll_mean = (nll * valid).sum() / valid.sum().clamp_min(1)
            extra = extra + ((nll * valid).sum(1) / valid.sum(1).clamp_min(1) if reduction == "none" else nll_mean)
            predicted = (lv.exp().mean(dim=(0, 3, 4)) * valid).sum() / valid.sum().clamp_min(1)
            info |= {"uncertainty_nll": nll_mean.item(), "predicted_mse": predicted.item()}  # calibrated: ~ mse
        if reduction == "none":
            return per_sample + extra, info
        return mse + extra, info

    def latent_cost(self, z: Tensor, z_goal: Tensor, pool: int | None = None, space: str | None = None,
                    levels: int | None = None) -> Tensor:
        """Planning cost: MSE between patch latents (..., N, D) after averaging k x k windows
        of the patch grid (k = ``pool``, default ``cem_cost_pool``) -> (...), the mean over
        ``levels`` (default ``cem_cost_levels``) windows k, 2k, 4k ...; in ``space`` "decoded"
        (default ``cem_cost_space``) between the patch decoder's images of those averages
        (it is linear, so they are the averages of the decoded patches, and its bias cancels)."""
        k0, n_levels = pool or self.config.cem_cost_pool, levels or self.config.cem_cost_levels
        z, z_goal = torch.broadcast_tensors(z.float(), z_goal.float())
        lead, d, side = z.shape[:-2], z.shape[-1], self.config.patches_per_side

        def pool_windows(x: Tensor, k: int) -> Tensor:
            grid = x.reshape(-1, side, side, d).permute(0, 3, 1, 2)
            return F.avg_pool2d(grid, k, ceil_mode=True).flatten(2).transpose(1, 2).reshape(*lead, -1, d)

        decoded = (space or self.config.cem_cost_space) == "decoded"
        costs = []
        for k in (k0 * 2**level for level in range(n_levels)):
            diff = pool_windows(z, k) - pool_windows(z_goal, k) if k > 1 else z - z_goal
            if decoded:
                diff = F.linear(diff, self.patch_decoder.weight.detach().float())
            costs.append(diff.pow(2).mean(dim=(-2, -1)))
        return torch.stack(costs).mean(0)

    def variance_cost(self, logvar: Tensor) -> Tensor:
        """Predicted log-variances (..., N, D) -> (...): the variance latent_cost's differences would add,
        with the patches' errors independent (a k x k window's average has 1/k^2 of their variance),
        averaged over the levels like the cost. Per patch (k = 1) it is exact."""
        k0, n_levels = self.config.cem_cost_pool, self.config.cem_cost_levels
        shrink = sum(1.0 / (k0 * 2**level) ** 2 for level in range(n_levels)) / n_levels
        return logvar.float().exp().mean(dim=(-2, -1)) * shrink

    def disagreement(self, z_members: Tensor) -> Tensor:
        """Ensemble spread of predicted latents (K, ..., N, D) -> (...): the variance over members,
        pooled like the cost and averaged over patches and dimensions (same units as latent_cost)."""
        mean = z_members.mean(0)
        return torch.stack([self.latent_cost(z, mean) for z in z_members]).mean(0)

    # ---- rollouts --------------------------------------------------------------------
    def _rollout_normalized(self, z_hist: Tensor, a_hist: Tensor, actions: Tensor, member: int = 0,
                            with_logvar: bool = False, past: list | None = None):
        """z_hist (B, h, N, D) real frames, a_hist (B, h-1, A) grips applied from the first
        h-1 of them, actions (B, T, A) normalised grips from the last frame on -> (B, T, N, D)
        (with ``with_logvar``, also each step's predicted log-variances (B, T, N, D)).
        Only real frames enter the transformer (padding would be invisible anyway).
        ``past``: history_kv()'s keys and values of these rows' first h-1 frames, if known."""
        n_hist = self.config.n_history
        dyn = self.members[member]
        if self.caches_rollout(dyn, z_hist.shape[1], actions.shape[1]):
            return self._rollout_cached(dyn, z_hist, a_hist, actions, with_logvar, past)
        zs, acts, preds, logvars = z_hist, a_hist, [], []
        for k in range(actions.shape[1]):
            acts = torch.cat([acts, actions[:, k : k + 1]], dim=1)
            out = self.predict_next(zs[:, -n_hist:], acts[:, -n_hist:], member=member, with_logvar=with_logvar)
            nxt = out[0][:, -1] if with_logvar else out[:, -1]
            if with_logvar:
                logvars.append(out[1][:, -1])
            preds.append(nxt)
            zs = torch.cat([zs, nxt[:, None]], dim=1)
        return (torch.stack(preds, dim=1), torch.stack(logvars, dim=1)) if with_logvar else torch.stack(preds, dim=1)

    def caches_rollout(self, dyn: LatentDynamics, frames: int, horizon: int) -> bool:
        return self.config.plan_kv_cache and dyn.first_anchored and frames + horizon - 1 <= self.config.n_history

    def history_kv(self, dyn: LatentDynamics, z_hist: Tensor, a_hist: Tensor) -> list | None:
        """Every layer's keys and values of the first h-1 history frames with the grips applied to them
        (None for a history of one frame): what every candidate's cached rollout from z_hist shares."""
        feats, past = self._dynamics_grip_features, None
        for j in range(z_hist.shape[1] - 1):
            _, past = dyn.step(z_hist[:, j : j + 1], a_hist[:, j : j + 1], past, feats(a_hist[:, j : j + 1]))
        return past

    def _rollout_cached(self, dyn: LatentDynamics, z_hist: Tensor, a_hist: Tensor, actions: Tensor,
                        with_logvar: bool = False, past: list | None = None):
        """_rollout_normalized computing each frame's tokens once (dynamics.step keeps the keys and values)."""
        feats = self._dynamics_grip_features
        past = past if past is not None else self.history_kv(dyn, z_hist, a_hist)
        preds, logvars = [], []
        z = z_hist[:, -1:]
        for k in range(actions.shape[1]):
            out = dyn.step(z, actions[:, k : k + 1], past, feats(actions[:, k : k + 1]), with_logvar)
            z, past = out[0], out[-1]
            preds.append(z[:, 0])
            if with_logvar:
                logvars.append(out[1][:, 0])
        return (torch.stack(preds, dim=1), torch.stack(logvars, dim=1)) if with_logvar else torch.stack(preds, dim=1)

    @torch.no_grad()
    def rollout(self, z_history_or_images, actions, history_actions=None, with_logvar: bool = False):
        """Predict latents after each grip. ``z_history_or_images``: images (see module doc),
        latents (B, N, D) or a latent history (B, h, N, D); ``actions`` (B, T, 4) and
        ``history_actions`` (B, h-1, 4) in dataset units. Returns (B, T, N, D) float32 (with
        ``with_logvar``, and the uncertainty head's log-variances of each step, the same shape)."""
        x = z_history_or_images
        is_latent = (isinstance(x, Tensor) and x.is_floating_point()
                     and tuple(x.shape[-2:]) == (self.config.n_patches, self.config.latent_dim))
        if not is_latent:
            z = self.encode(x)[:, None]
        else:
            z = x.to(self.device).float()
            z = z[:, None] if z.ndim == 3 else z
        actions = self.normalize_actions(torch.as_tensor(actions, dtype=torch.float32, device=self.device))
        if history_actions is None:
            if z.shape[1] > 1:
                raise ValueError(f"a latent history of {z.shape[1]} frames needs history_actions (B, {z.shape[1] - 1}, 4)")
            a_hist = actions[:, :0]
        else:
            a_hist = self.normalize_actions(torch.as_tensor(history_actions, dtype=torch.float32, device=self.device))
        with autocast(self.device, self.config.plan_bf16, "plan_bf16"):
            out = self._rollout_normalized(z, a_hist, actions, with_logvar=with_logvar)
        return tuple(o.float() for o in out) if with_logvar else out.float()

    # ---- planning --------------------------------------------------------------------
    def planning_cost(self, z_hist: Tensor, a_hist: Tensor, z_goal: Tensor, horizon: int):
        """CEM's cost_fn for B problems: normalised candidates (B, S, T, A) -> (B, S)."""
        cfg = self.config
        b = z_hist.shape[0]
        micro = max(1, cfg.plan_microbatch)
        with autocast(self.device, cfg.plan_bf16, "plan_bf16"):  # a replan's history: the same for all candidates
            known = [self.history_kv(dyn, z_hist, a_hist) if self.caches_rollout(dyn, z_hist.shape[1], horizon)
                     else None for dyn in self.members]

        def cost_fn(candidates: Tensor) -> Tensor:  # (B, S, T, A) -> (B, S)
            s = candidates.shape[1]
            flat = candidates.reshape(b * s, horizon, -1)
            costs, uncertain = [], cfg.cem_uncertainty_weight > 0
            for lo in range(0, b * s, micro):  # goals x samples flattened into micro-batches
                idx = torch.arange(lo, min(lo + micro, b * s), device=flat.device) // s
                with autocast(self.device, cfg.plan_bf16, "plan_bf16"):
                    outs = [self._rollout_normalized(z_hist[idx], a_hist[idx], flat[lo : lo + micro], m, uncertain,
                                                     None if kv is None else [(k[idx], v[idx]) for k, v in kv])
                            for m, kv in enumerate(known)]
                preds = torch.stack([o[0] if uncertain else o for o in outs]).float()  # (K, m, T, N, D)
                sq = self.latent_cost(preds, z_goal[idx, None]).mean(0)  # (m, T), the members' mean
                cost = sq[:, -1] if cfg.cem_cost == "final" else sq.sum(1)
                if uncertain:  # the delta model's errors add up over the steps: z_T's variance is their sum
                    var = self.variance_cost(torch.stack([o[1] for o in outs])).mean(0)  # (m, T)
                    cost = cost + cfg.cem_uncertainty_weight * (var.sum(1) if cfg.cem_cost == "final"
                                                                 else var.cumsum(1).sum(1))
                if cfg.ensemble_size > 1 and cfg.cem_disagreement_weight > 0:
                    cost = cost + cfg.cem_disagreement_weight * self.disagreement(preds[:, :, -1])
                costs.append(cost)
            return torch.cat(costs).reshape(b, s)

        return cost_fn

    def run_cem(self, cost_fn, b: int, horizon: int, init_mean: Tensor | None = None, progress: str | None = None):
        """cem_plan with this policy's CEM settings, seed and prior proposals (progress: a bar's description)."""
        cfg = self.config
        gen = None
        if cfg.seed is not None:
            gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        return cem_plan(cost_fn, b, horizon, len(cfg.action_low), samples=cfg.cem_samples,
                        iterations=cfg.cem_iterations, elites=cfg.cem_elites, init_mean=init_mean,
                        init_std=cfg.cem_init_std, min_std=cfg.cem_min_std, momentum=cfg.cem_momentum,
                        pick=cfg.cem_pick, device=self.device, generator=gen, keep_elites=cfg.kept_elites(), progress=progress,
                        prior=self._prior_proposals(b, horizon, init_mean) if cfg.cem_prior else None)

    @torch.no_grad()
    def _plan_latent(self, z_hist: Tensor, a_hist: Tensor, z_goal: Tensor, horizon: int,
                     init_mean: Tensor | None, progress: str | None = None) -> tuple[Tensor, dict]:
        """CEM for B problems at once; returns normalised plans (B, T, A) and info."""
        cost_fn = self.planning_cost(z_hist, a_hist, z_goal, horizon)
        res = self.run_cem(cost_fn, z_hist.shape[0], horizon, init_mean, progress)
        plan, cost = res.best_actions, res.best_cost
        if self.config.cem_grad_steps:
            with torch.inference_mode(False):  # lerobot-eval steps policies in inference mode, whose tensors
                z_hist, a_hist, z_goal = (t.clone() for t in (z_hist, a_hist, z_goal))  # autograd cannot save
                plan, cost = self.refine_by_gradient(self.planning_cost(z_hist, a_hist, z_goal, horizon),
                                                     *self.gradient_starts(res), progress)  # it copies the starts
        return plan, {"cem_costs": res.iteration_costs, "final_cost": cost, "mean": res.mean}

    def refine_by_gradient(self, cost_fn, plans: Tensor, costs: Tensor,
                           progress: str | None = None) -> tuple[Tensor, Tensor]:
        """cem_grad_steps of Adam on normalised plans (B, S, T, A), each of the S starts on its own, down
        cost_fn's gradient, clipped to the action box -> per problem the lowest-cost plan seen over all
        starts and steps, the given ones included (B, T, A), and its cost (B,). With cem_grad_noise the
        steps and the choice follow the smoothed cost (robust_cost); the cost returned is cost_fn's."""
        cfg = self.config
        objective = self.robust_cost(cost_fn, plans.shape) if cfg.cem_grad_noise else cost_fn
        known = not cfg.cem_grad_noise  # the given costs are cost_fn's, not the smoothed ones
        best = plans.clone()
        best_cost = costs.clone().float() if known else torch.full_like(costs, float("inf"), dtype=torch.float32)

        def keep(c: Tensor) -> None:
            better = c < best_cost
            best[better], best_cost[better] = x.detach()[better], c[better]

        x = plans.detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([x], lr=cfg.cem_grad_lr)
        for step in tqdm(range(cfg.cem_grad_steps), desc=progress and f"{progress}: gradient steps", unit="step",
                         leave=False, disable=progress is None):
            with torch.enable_grad():
                c = objective(x).float()
                (x.grad,) = torch.autograd.grad(c.sum(), x)  # the actions' gradient only: none into the weights
            if step or not known:  # step 0 scores the given plans again, whose costs are known
                keep(c.detach())
            opt.step()
            with torch.no_grad():
                x.clamp_(-1.0, 1.0)
        with torch.no_grad():
            keep(objective(x).float())
            pick = best_cost.argmin(dim=1)
            rows = torch.arange(best.shape[0], device=best.device)
            plan, cost = best[rows, pick], best_cost[rows, pick]
            return plan, cost if known else cost_fn(plan[:, None]).float()[:, 0]

    def robust_cost(self, cost_fn, shape: torch.Size):
        """cost_fn smoothed for plans of ``shape`` (B, S, T, A): the mean cost over cem_grad_draws Gaussian
        perturbations of std cem_grad_noise, clipped to the box, drawn once (from the policy's seed) so
        that every step and start of a problem is scored on the same ones."""
        cfg = self.config
        gen = torch.Generator(device=self.device).manual_seed(cfg.seed if cfg.seed is not None else 0)
        b, s, draws = shape[0], shape[1], cfg.cem_grad_draws
        eps = cfg.cem_grad_noise * torch.randn((b, 1, draws, *shape[2:]), generator=gen, device=self.device)

        def smoothed(x: Tensor) -> Tensor:  # (B, S, T, A) -> (B, S)
            return cost_fn((x[:, :, None] + eps).clamp(-1.0, 1.0).flatten(1, 2)).reshape(b, s, draws).mean(-1)

        return smoothed

    def gradient_starts(self, res) -> tuple[Tensor, Tensor]:
        """CEM's plan and the next cem_grad_starts - 1 of its last elites: (B, S, T, A), (B, S)."""
        extra = self.config.cem_grad_starts - 1
        plans, costs = res.best_actions[:, None], res.best_cost[:, None].float()
        if extra:
            plans = torch.cat([plans, res.elites[:, 1 : 1 + extra]], dim=1)
            costs = torch.cat([costs, res.elite_cost[:, 1 : 1 + extra].float()], dim=1)
        return plans, costs

    def _prior_proposals(self, b: int, horizon: int, init_mean: Tensor | None) -> Tensor:
        """(B, P [+1], horizon, A) normalised: the stored training windows (their last `horizon`
        grips when fewer are planned, e.g. MPC's later replans), then the warm start if any."""
        windows = self.config.cem_prior_actions
        if windows is None:
            raise ValueError("policy.cem_prior=true but policy.cem_prior_actions is empty: build the policy from a "
                             "deform-export dataset (its train split's grips are read) or pass the sequences")
        prior = torch.as_tensor(windows, dtype=torch.float32, device=self.device)
        if horizon > prior.shape[1]:
            raise ValueError(f"planning {horizon} grips, but policy.cem_prior_actions holds {prior.shape[1]}-grip "
                             f"sequences: plan at most {prior.shape[1]} grips or set policy.cem_prior=false")
        prior = self.normalize_actions(prior[:, prior.shape[1] - horizon:]).expand(b, -1, -1, -1)
        return prior if init_mean is None else torch.cat([prior, init_mean[:, None].to(prior)], dim=1)

    def latent_history(self, current_images, history_images=None, history_actions=None) -> tuple[Tensor, Tensor]:
        """(B, h, N, D) latents of the last n_history frames observed, the current one last, and the
        (B, h-1, A) normalised grips applied between them; without a history, the current frame alone.
        ``history_images``: (B, k, ...) the frames before the current one, oldest first (each as
        ``encode`` takes images); ``history_actions``: (B, k, 4) in dataset units, the grip applied
        after each of them (the last one led to the current frame)."""
        z_now = self.encode(current_images)
        b, n_act = z_now.shape[0], len(self.config.action_low)
        if (history_images is None) != (history_actions is None):
            raise ValueError("plan: history_images and history_actions go together (the frames seen before the "
                             "current one and the grips applied after each)")
        acts = z_now.new_zeros(b, 0, n_act)
        if history_actions is not None:
            acts = torch.as_tensor(history_actions, dtype=torch.float32, device=self.device)
            if acts.ndim != 3 or acts.shape[2] != n_act or tuple(history_images.shape[:2]) != (b, acts.shape[1]):
                raise ValueError(f"plan: history_images of shape {tuple(history_images.shape)} and history_actions "
                                 f"of shape {tuple(acts.shape)} for {b} current images: expected (B={b}, k, ...) "
                                 f"images and (B={b}, k, {n_act}) grips, one grip after each frame")
        k = acts.shape[1]
        keep = min(k, self.config.n_history - 1)  # the dynamics sees n_history frames, the current one included
        if keep == 0:
            return z_now[:, None], z_now.new_zeros(b, 0, n_act)
        z_past = self.encode(history_images[:, k - keep:].reshape(b * keep, *history_images.shape[2:]))
        z_hist = torch.cat([z_past.reshape(b, keep, *z_now.shape[1:]), z_now[:, None]], dim=1)
        return z_hist, self.normalize_actions(acts[:, k - keep:])

    def warm_start_mean(self, init_actions, b: int, horizon: int) -> Tensor | None:
        """plan's ``init_actions`` (B, T, 4) in dataset units -> CEM's normalised starting mean (or None)."""
        if init_actions is None:
            return None
        init = torch.as_tensor(init_actions, dtype=torch.float32, device=self.device)
        if tuple(init.shape) != (b, horizon, len(self.config.action_low)):
            raise ValueError(f"plan: init_actions of shape {tuple(init.shape)}: expected "
                             f"({b}, {horizon}, {len(self.config.action_low)}) (B, horizon, A)")
        return self.normalize_actions(init).clamp(-1.0, 1.0)

    @torch.no_grad()
    def plan(self, current_images, goal_images, horizon: int | None = None, *, history_images=None,
             history_actions=None, init_actions=None, progress: str | None = None) -> tuple[np.ndarray, dict]:
        """Plan T grips from each current image toward its goal image (all B at once). ``progress``: a tqdm
        bar with this description over CEM's iterations and the gradient steps (None: none). Optional, for
        replanning inside an episode: the frames observed and grips executed before the current image
        (``latent_history``; the model then sees what it was trained with), and ``init_actions``
        (B, T, 4) in dataset units, e.g. the previous plan's remaining grips: CEM's starting mean, and
        one of the prior's proposals (so it is scored) when the prior is on."""
        t0 = time.perf_counter()
        horizon = horizon or self.config.horizon
        z_hist, a_hist = self.latent_history(current_images, history_images, history_actions)
        zg = self.encode(goal_images)
        if z_hist.shape[0] != zg.shape[0]:
            raise ValueError(f"plan: {z_hist.shape[0]} current images but {zg.shape[0]} goal images")
        init_mean = self.warm_start_mean(init_actions, zg.shape[0], horizon)
        plan, info = self._plan_latent(z_hist, a_hist, zg, horizon, init_mean, progress)
        actions = self.unnormalize_actions(plan).cpu().numpy().astype(np.float32)
        return actions, {"cem_costs": info["cem_costs"].cpu().numpy(), "final_cost": info["final_cost"].cpu().numpy(),
                         "plan_time_s": time.perf_counter() - t0}

    def _plan_from_batch(self, batch: dict[str, Tensor], remember: bool) -> Tensor:
        cfg = self.config
        if cfg.goal_key not in batch:
            raise KeyError(f"select_action/predict_action_chunk need the goal image under {cfg.goal_key!r} "
                           f"(policy.goal_key); batch keys: {sorted(batch)}")
        current = batch[cfg.image_key]
        current = current[:, -1] if current.ndim == 5 else current  # (B, T, 3, H, W) -> newest frame
        goal = batch[cfg.goal_key]
        goal = goal[:, -1] if goal.ndim == 5 else goal
        z_now, z_goal = self.encode(current), self.encode(goal)
        b = z_now.shape[0]
        zs = list(self._z_history) if self._z_history and self._z_history[-1].shape[0] == b else []
        acts = list(self._a_history)[-(len(zs)):] if zs and self.config.n_history > 1 else []
        zs = (zs + [z_now])[-cfg.n_history:]
        acts = acts[-(len(zs) - 1):] if len(zs) > 1 else []
        z_hist = torch.stack(zs, dim=1)
        a_hist = torch.stack(acts, dim=1) if acts else z_now.new_zeros(b, 0, len(cfg.action_low))
        warm = self._warm_mean if (cfg.warm_start and self._warm_mean is not None
                                   and self._warm_mean.shape[0] == b) else None
        plan, info = self._plan_latent(z_hist, a_hist, z_goal, cfg.horizon, warm)
        if remember:
            self._z_history.clear()
            self._z_history.extend(zs)
            shift = cfg.n_action_steps  # warm start: drop the grips about to run, pad with the centre
            self._warm_mean = torch.cat([info["mean"][:, shift:], info["mean"].new_zeros(b, shift, plan.shape[-1])], 1)
        return plan

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.unnormalize_actions(self._plan_from_batch(batch, remember=False))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Next grip (B, 4) in dataset units; replans every ``n_action_steps`` grips."""
        if not self._action_queue:
            plan = self._plan_from_batch(batch, remember=True)
            self._action_queue.extend(plan[:, : self.config.n_action_steps].unbind(1))
        else:  # still record the newly observed frame in the history
            current = batch[self.config.image_key]
            self._z_history.append(self.encode(current[:, -1] if current.ndim == 5 else current))
        action = self._action_queue.popleft()
        self._a_history.append(action)
        return self.unnormalize_actions(action)
