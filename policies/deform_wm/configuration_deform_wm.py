"""DeformWMConfig: every constant of the world-model policy (encoder, dynamics, loss, CEM).

Registered as LeRobot policy type ``deform_wm``. The sizes are the paper's (depth 6, width
384, batch 8, 10 epochs, history 3, CEM 16 x 20); tests override them with tiny values. Six
defaults differ from the paper because they measurably plan better on its protocol (the
policy README has the figures; each can be switched back): a patch-reconstruction loss for
the learned encoder, gripper-frame action features, residual (delta) prediction, AdamW 5e-4
with warmup and cosine decay (the paper: 1e-4 constant), a cost on 2 x 2 patch averages, and
CEM that first scores the training data's own grip sequences (cem_prior).
Choices the paper leaves open, fixed here:
- 6 heads of 64 (SDPA's fast path prefers head dim 64) and MLP 4 x 384 = 1536;
- the policy normalises actions itself (min-max to [-1, 1] from the dataset stats it
  stores as buffers), so the processor pipeline uses IDENTITY everywhere and
  ``select_action`` / ``plan`` return dataset units exactly once, with no unnormaliser.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from policies.deform_wm.planner import CEM_PICKS

ENCODERS = ("learned", "dinov2")
SCHEDULES = ("constant", "cosine")
CEM_COSTS = ("final", "sum")
CEM_COST_SPACES = ("latent", "decoded")
TEMPORAL_ANCHORS = ("first", "last")


@PreTrainedConfig.register_subclass("deform_wm")
@dataclass
class DeformWMConfig(PreTrainedConfig):
    push_to_hub: bool = False  # LeRobot's default is True (and then demands a repo_id); opt in instead

    # --- data keys and windows -------------------------------------------------------
    image_key: str = "observation.images.top"
    goal_key: str = "observation.images.goal"  # goal image at inference (select_action)
    n_history: int = 3  # frames the dynamics sees; training windows t-H+1..t -> t+1

    # Everything IDENTITY: pixels are scaled inside the encoders (ImageNet mean/std),
    # actions are min-max normalised inside the policy (see module docstring).
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    # Fallback action range (dataset units: x, y, z in m, r in rad) used only when the
    # policy is built without dataset stats; the grip contract of deform_dataset.
    action_low: list[float] = field(default_factory=lambda: [-0.06, -0.06, 0.0, -math.pi / 2])
    action_high: list[float] = field(default_factory=lambda: [0.06, 0.06, 0.12, math.pi / 2])

    # --- observation encoder ---------------------------------------------------------
    encoder: str = "learned"  # "learned" (patch linear + LayerNorm) | "dinov2" (frozen ViT-S/14)
    encoder_input_size: int = 196  # px; 196 / 14 = 14 x 14 = 196 patches
    patch_size: int = 14
    latent_dim: int = 384  # patch latent width (DINOv2 ViT-S: 384, fixed)
    encoder_weights: str | None = None  # dinov2: path to the official dinov2_vits14_pretrain.pth
    encoder_random_init: bool = False  # dinov2 with random weights: tests only, never silent
    feature_cache_size: int = 4096  # frozen-encoder features cached per distinct frame

    # --- anti-collapse (learned encoder only) -----------------------------------------
    # A linear patch decoder (latent -> the encoder's standardised 14x14 RGB patch) trained on
    # the same latents: a constant embedding cannot reconstruct, and latent distances stay
    # close to pixel distances (which follow Chamfer distance; VICReg's whitening does not).
    recon_weight: float = 1.0
    # VICReg variance + covariance terms, the alternative (off by default; 1.0 / 0.04 is VICReg's ratio).
    vc_std_target: float = 1.0  # hinge: per-dimension std over the batch must reach this
    vc_var_weight: float = 0.0
    vc_cov_weight: float = 0.0

    # --- dynamics (ViT predictor, frame-causal, no CLS / pooling) ----------------------
    depth: int = 6
    width: int = 384
    n_heads: int = 6
    mlp_dim: int = 1536
    action_embed_hidden: int = 128
    dropout: float = 0.0
    # Also embed every patch's position in the gripper's frame (along / across the finger axis,
    # and the grip depth): the grip acts locally, and 150 transitions are too few for the ViT to
    # learn from a global 4-d action which patches it touches. Needs the camera's field of view.
    gripper_frame_actions: bool = True
    # m of floor across the image. None: read from the dataset's meta/deform_sim.json when the
    # policy is built for training (simulator_meta.py); config.json then carries it.
    camera_view_size: float | None = None
    # Temporal positions count from the first real frame of the window ("first"), so a rollout
    # can cache every earlier frame's keys and values (plan_kv_cache); "last" (checkpoints from
    # before 2026-12-14, which load as "last") puts the newest frame at the last position.
    temporal_anchor: str = "first"
    predict_delta: bool = True  # dynamics predicts z_{t+1} - z_t (head zero-initialised: starts as "no change")
    # bf16 autocast inside forward (loss in fp32). None: where this device computes bf16 natively
    # (CUDA; a CPU with AMX or AVX512-BF16: 2-3x faster), fp32 elsewhere (an AVX2 CPU emulates
    # bf16, 12-17x slower than fp32); precision.py. True / False force it.
    train_bf16: bool | None = None
    # Multi-step loss (TD-MPC2's latent consistency): also roll the dynamics open loop from the
    # first real frame of each window, feeding back its own predictions, and add the MSE of those
    # predictions x this weight. Planning rolls out open loop, so this trains what CEM uses.
    multistep_weight: float = 0.0
    # Noise injection (Sanchez-Gonzalez et al. 2020, "Learning to Simulate"): in training, Gaussian
    # noise of this std (latent units) on the dynamics' input latents after each window's first
    # real frame, the frames a plan's rollout feeds back from its own predictions; the target stays
    # the clean next frame, so the model learns to correct errors like its own at no extra passes.
    dynamics_input_noise: float = 0.0
    # Ensemble of independently initialised dynamics sharing the encoder; the planning cost adds
    # cem_disagreement_weight x the members' variance of the predicted final latents (pooled like
    # the cost), so CEM avoids grips the model does not know.
    ensemble_size: int = 1
    # A second head predicts the log-variance of each patch latent's next-step error, trained by the
    # Gaussian NLL on the detached mean, features and target (the mean model trains exactly as
    # without it). CEM's cost then adds cem_uncertainty_weight x the predicted variance summed over
    # the rollout's steps: 1 makes the cost the expected squared error (the patches' errors taken as
    # independent, so a k x k window's average has 1/k^2 of their variance), and a grip whose outcome
    # the model cannot tell is no longer scored as if it could (measured: it plans worse, policy
    # README, session 20). uncertainty_only trains the head alone, to fit one to a trained checkpoint:
    # deform-train --policy.path=CKPT --policy.uncertainty_head=true --policy.uncertainty_only=true.
    uncertainty_head: bool = False
    uncertainty_only: bool = False

    # --- CEM planner -------------------------------------------------------------------
    horizon: int = 3  # grips planned per call (T)
    n_action_steps: int = 1  # grips select_action executes before replanning
    cem_samples: int = 16
    cem_iterations: int = 20
    cem_elites: int = 4
    # The best K elites of an iteration compete again in the next at their known cost (iCEM's elite
    # reuse; planner.py). None: all cem_elites of them (the default since 2026-12-20, measured in the
    # policy README); 0: classic CEM, which refits from each iteration's new samples alone, as
    # checkpoints saved before the field plan.
    cem_keep_elites: int | None = None
    cem_init_std: float = 1.0  # in normalised action space, where the dataset range is [-1, 1]
    cem_min_std: float = 0.05
    cem_momentum: float = 0.0  # fraction of the previous mean/std kept at each update
    cem_cost: str = "final"  # "final": ||z_T - z_goal||^2, "sum": summed over the T steps
    # The plan returned: "best", the lowest-cost sample seen; "mean", the final elite mean (less
    # exposed to the model's errors: the best of 320 samples is the most overrated one).
    cem_pick: str = "best"
    # Side of the square window of patches averaged before the cost (1: per-patch, the paper's).
    # Per-patch distances of the learned encoder are dominated by surface texture; averaging
    # 2 x 2 patches keeps the silhouette (benchmarks/latent_cost_alignment.py measures this).
    cem_cost_pool: int = 2
    # Levels of a pyramid of such windows: the cost is the mean of the MSEs after averaging windows
    # of cem_cost_pool x 2^l patches, l = 0..levels-1 (1: the one window above). The patch decoder
    # is linear, so a coarser window compares a blurred image: its distance keeps growing after two
    # silhouettes stop overlapping, where the fine one no longer changes.
    cem_cost_levels: int = 1
    # Where the cost compares the pooled patches: "latent", the encoder's (LayerNorm'd) latents, or
    # "decoded", their image under the linear patch decoder (recon_weight > 0): a metric on the
    # latents that keeps only what shows in the pixels (benchmarks/latent_cost_alignment.py ranks
    # shapes by both; the policy README has the figures).
    cem_cost_space: str = "latent"
    # Gradient steps on CEM's plan through the differentiable rollout (CEM-GD hybrids): Adam on the
    # normalised grips, clipped to the box, the lowest-cost sequence seen kept, so the model's cost of
    # the plan never rises. 20 by default since 2026-12-22 (measured in the policy README: closer on
    # both suites at both data budgets, for 1.1-1.2x the plan time); 0: CEM's plan as it is, as
    # checkpoints saved before the field plan.
    cem_grad_steps: int = 20
    cem_grad_lr: float = 0.02  # Adam's step in normalised action units (the box is [-1, 1])
    # How many of CEM's plans the steps refine, each on its own (CEM-GD: its plan and the next best
    # elites of its last iteration, at most cem_elites); the lowest-cost result is executed. 1: CEM's plan.
    cem_grad_starts: int = 1
    # Robust gradient steps: the steps descend, and the plan is chosen by, the mean cost over
    # cem_grad_draws fixed Gaussian perturbations of this std (normalised units, the box is [-1, 1]),
    # so a grip sequence wins only if its neighbours also land near the goal (a narrow minimum of
    # the cost is where the model's error is likelier than the physics). 0: the plain cost.
    cem_grad_noise: float = 0.0
    cem_grad_draws: int = 4
    cem_disagreement_weight: float = 0.0  # ensemble_size > 1 only
    cem_uncertainty_weight: float = 0.0  # uncertainty_head only: weight of the predicted variance in the cost
    # CEM first scores the training episodes' own horizon-grip sequences (and the warm start) and
    # starts its Gaussian at their elites (action_prior.py): the model is most right on those grips.
    # cem_prior_actions (P, horizon, A) in dataset units is read from the dataset's train split when
    # the policy is built for training, and kept here so a checkpoint needs no dataset. Checkpoints
    # saved before the field existed load with it off. A policy built without a dataset must set it
    # false or pass the sequences (planning refuses an empty prior).
    cem_prior: bool = True
    # Also propose the windows of derived episodes (deform-augment's moved copies); off: only the
    # simulated episodes' windows (the same plans at 1/8 of the prior's scoring, policy README).
    cem_prior_copies: bool = False
    cem_prior_actions: list[list[list[float]]] | None = None
    plan_bf16: bool | None = None  # bf16 autocast for planning, rollouts and the frozen encoder; None as train_bf16
    # Rollouts keep each frame's keys and values and compute only the new frame per step (the same
    # predictions, ~2x fewer FLOPs at T = 3); needs temporal_anchor="first" and a rollout that fits
    # in n_history frames, else the full recompute runs (False: always, e.g. as a benchmark baseline).
    plan_kv_cache: bool = True
    plan_microbatch: int = 16  # rollouts per forward (goals x samples flattened); 16 measured best (benchmarks)
    warm_start: bool = True
    seed: int | None = None  # planner RNG seed; None: torch's global RNG

    # --- training preset (lerobot-train reads these through get_optimizer_preset) --------
    optimizer_lr: float = 5e-4  # peak lr of the schedule (the paper: 1e-4 constant)
    optimizer_weight_decay: float = 1e-2
    optimizer_grad_clip_norm: float = 1.0
    optimizer_schedule: str = "cosine"  # "cosine": linear warmup, cosine decay | "constant" (the paper's)
    optimizer_warmup_fraction: float = 0.05  # of the run's steps (cosine only)
    optimizer_final_lr_fraction: float = 0.05  # lr at the last step / optimizer_lr (cosine only)

    def __post_init__(self):
        super().__post_init__()
        if self.encoder not in ENCODERS:
            raise ValueError(f"policy.encoder={self.encoder!r}: expected one of {ENCODERS}")
        if self.optimizer_schedule not in SCHEDULES:
            raise ValueError(f"policy.optimizer_schedule={self.optimizer_schedule!r}: expected one of {SCHEDULES}")
        if self.cem_cost not in CEM_COSTS:
            raise ValueError(f"policy.cem_cost={self.cem_cost!r}: expected one of {CEM_COSTS}")
        if self.cem_pick not in CEM_PICKS:
            raise ValueError(f"policy.cem_pick={self.cem_pick!r}: expected one of {CEM_PICKS}")
        if self.temporal_anchor not in TEMPORAL_ANCHORS:
            raise ValueError(f"policy.temporal_anchor={self.temporal_anchor!r}: expected one of {TEMPORAL_ANCHORS}")
        self.check_cost_space()
        self.check_cem_iterations()
        if not 1 <= self.cem_cost_pool <= self.patches_per_side:
            raise ValueError(f"policy.cem_cost_pool={self.cem_cost_pool}: expected 1..{self.patches_per_side} "
                             f"(patches per side)")
        self.check_cost_levels()
        self.check_uncertainty()
        if self.encoder_input_size % self.patch_size:
            raise ValueError(
                f"policy.encoder_input_size={self.encoder_input_size} is not a multiple of "
                f"policy.patch_size={self.patch_size}"
            )
        if self.encoder == "dinov2" and (self.latent_dim != 384 or self.patch_size != 14):
            raise ValueError(
                f"policy.encoder=dinov2 is ViT-S/14: needs latent_dim=384 and patch_size=14, "
                f"got {self.latent_dim} and {self.patch_size}"
            )
        if self.width % self.n_heads:
            raise ValueError(f"policy.width={self.width} not divisible by policy.n_heads={self.n_heads}")
        if not 1 <= self.cem_elites <= self.cem_samples:
            raise ValueError(
                f"policy.cem_elites={self.cem_elites}: expected 1..cem_samples={self.cem_samples}"
            )
        if self.cem_grad_steps < 0 or not self.cem_grad_lr > 0:
            raise ValueError(f"policy.cem_grad_steps={self.cem_grad_steps}, policy.cem_grad_lr={self.cem_grad_lr}: "
                             f"expected steps >= 0 and lr > 0")
        if not (0 <= self.cem_grad_noise < float("inf")) or self.cem_grad_draws < 1:
            raise ValueError(f"policy.cem_grad_noise={self.cem_grad_noise}, policy.cem_grad_draws="
                             f"{self.cem_grad_draws}: expected a finite noise >= 0 and draws >= 1")
        if not 1 <= self.cem_grad_starts <= self.cem_elites:
            raise ValueError(f"policy.cem_grad_starts={self.cem_grad_starts}: expected 1..cem_elites={self.cem_elites} "
                             "(CEM's plan and the next best of its last elites)")
        if self.cem_keep_elites is not None and not 0 <= self.cem_keep_elites <= self.cem_elites:
            raise ValueError(f"policy.cem_keep_elites={self.cem_keep_elites}: expected 0..cem_elites={self.cem_elites} "
                             "or null (all of them)")
        if self.n_history < 1 or self.horizon < 1:
            raise ValueError(f"policy.n_history={self.n_history}, horizon={self.horizon}: expected >= 1")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"policy.n_action_steps={self.n_action_steps}: expected 1..horizon")
        if self.ensemble_size < 1:
            raise ValueError(f"policy.ensemble_size={self.ensemble_size}: expected >= 1")
        if self.multistep_weight < 0 or self.cem_disagreement_weight < 0:
            raise ValueError(f"policy.multistep_weight={self.multistep_weight}, policy.cem_disagreement_weight="
                             f"{self.cem_disagreement_weight}: expected >= 0")
        if not self.dynamics_input_noise >= 0:
            raise ValueError(f"policy.dynamics_input_noise={self.dynamics_input_noise}: expected >= 0")
        if len(self.action_low) != len(self.action_high):
            raise ValueError("policy.action_low and policy.action_high differ in length")
        if self.cem_prior_actions is not None:
            shape = np.asarray(self.cem_prior_actions, dtype=np.float64).shape
            if len(shape) != 3 or shape[0] < 1 or shape[1] != self.horizon or shape[2] != len(self.action_low):
                raise ValueError(f"policy.cem_prior_actions of shape {shape}: expected (>= 1 sequences, "
                                 f"horizon={self.horizon}, {len(self.action_low)})")
        if self.camera_view_size is not None and not self.camera_view_size > 0:
            raise ValueError(f"policy.camera_view_size={self.camera_view_size}: expected > 0 m")

    def check_cem_iterations(self) -> None:
        # 0 iterations: the plan is the prior proposal the model ranks best (no search of its own)
        if self.cem_iterations < 0 or (self.cem_iterations == 0 and (not self.cem_prior or self.cem_pick != "best")):
            raise ValueError(f"policy.cem_iterations={self.cem_iterations} (cem_prior={self.cem_prior}, cem_pick="
                             f"{self.cem_pick!r}): expected >= 1, or 0 with cem_prior=true and cem_pick='best'")

    def check_cost_levels(self) -> None:
        coarsest = self.cem_cost_pool * 2 ** max(self.cem_cost_levels - 1, 0)
        if self.cem_cost_levels < 1 or coarsest > self.patches_per_side:
            raise ValueError(f"policy.cem_cost_levels={self.cem_cost_levels}: expected >= 1 with the coarsest window "
                             f"cem_cost_pool x 2^(levels-1) = {coarsest} <= {self.patches_per_side} (patches per side)")

    def check_uncertainty(self) -> None:
        if self.cem_uncertainty_weight < 0:
            raise ValueError(f"policy.cem_uncertainty_weight={self.cem_uncertainty_weight}: expected >= 0")
        if (self.cem_uncertainty_weight > 0 or self.uncertainty_only) and not self.uncertainty_head:
            flag = "cem_uncertainty_weight" if self.cem_uncertainty_weight > 0 else "uncertainty_only"
            raise ValueError(f"policy.{flag} needs policy.uncertainty_head=true (a checkpoint without the head: "
                             "fit one with deform-train --policy.path=CKPT --policy.uncertainty_head=true "
                             "--policy.uncertainty_only=true)")

    def check_cost_space(self) -> None:
        if self.cem_cost_space not in CEM_COST_SPACES:
            raise ValueError(f"policy.cem_cost_space={self.cem_cost_space!r}: expected one of {CEM_COST_SPACES}")
        if self.cem_cost_space == "decoded" and (self.encoder != "learned" or self.recon_weight <= 0):
            raise ValueError(f"policy.cem_cost_space=decoded needs the patch decoder of the learned encoder "
                             f"(policy.encoder=learned, policy.recon_weight > 0), got encoder={self.encoder!r}, "
                             f"recon_weight={self.recon_weight}")

    @property
    def patches_per_side(self) -> int:
        return self.encoder_input_size // self.patch_size

    @property
    def n_patches(self) -> int:
        return self.patches_per_side**2

    # Frames t-H+1 .. t+1 (the +1 is the target) and actions t-H+1 .. t, in frames.
    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_history, 2))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_history, 1))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        if self.optimizer_schedule == "constant":
            return None
        # LeRobot rescales warmup and decay to the run's --steps when they exceed it: a horizon
        # longer than any run makes the schedule "warmup fraction, then cosine to the end".
        horizon = 1_000_000
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=round(self.optimizer_warmup_fraction * horizon), num_decay_steps=horizon,
            peak_lr=self.optimizer_lr, decay_lr=self.optimizer_lr * self.optimizer_final_lr_fraction)

    def kept_elites(self) -> int:
        """cem_keep_elites resolved: None keeps every elite."""
        return self.cem_elites if self.cem_keep_elites is None else self.cem_keep_elites

    def validate_features(self) -> None:
        if self.image_key not in self.image_features:
            raise ValueError(
                f"policy.image_key={self.image_key!r} is not an image feature of the dataset; "
                f"image features: {list(self.image_features)}"
            )
        if self.action_feature is None or self.action_feature.shape != (len(self.action_low),):
            shape = None if self.action_feature is None else self.action_feature.shape
            raise ValueError(f"dataset 'action' shape {shape}: expected ({len(self.action_low)},)")
