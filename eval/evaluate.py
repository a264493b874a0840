"""deform-eval: plan grips toward goal shapes with one or several checkpoints, execute them in the
simulator, and compare with baselines on the same goals.

    deform-eval --policy.path=outputs/train/learned,outputs/train/dinov2 --output_dir=outputs/eval

Writes results.json, results.md, results.png and rollouts.rrd into --output_dir (refusing to
replace an earlier run's files without --overwrite=true), the goal set into <output_dir>/goals
(reuse it with --goals.path), and an "Evaluation" section into each checkpoint's README.md.
Methods: one per checkpoint ("deform_wm[<encoder>]"), then the baselines noop (the untouched
cube), random (grips from the training distribution, mean over --random.draws draws) and replay
(the goal's own grips: about 0, proof of determinism).

Simulator settings come from the checkpoints (pretrained_model/deform_sim.json, copied from the
training dataset by the policy when it was trained), else from the goal set, else the defaults
(eval/settings.py). --sim.*, --grip.*, --render.* flags may only add to them: a flag that
contradicts the checkpoint, or a goal set made with other settings, is refused.

Three steps: ``resolve`` checks every input and flag before anything is simulated; ``run_suite``
runs each method (a function (goal set, executor, settings) -> one GoalRun per goal) and scores
the rollouts against the goals; ``write_reports`` writes the files. A method plans with the
policy's ``plan`` (no history, no warm start: the paper's protocol); lerobot-eval drives the same
planner through ``select_action``, which from a fresh episode gives the same plan
(tests/test_planner.py::test_select_action_and_plan_agree_from_a_fresh_episode).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deform_dataset.distributed import RayArgs, check_executor
from eval import report
from eval.cards import update_model_card
from eval.executors import default_workers, make_executor
from eval.goals import GOAL_DEFAULTS, SUITE_NAMES, GoalSet, action_array, goal_suite, make_goal_set, plain_dict
from eval.metrics import SHAPE_METRICS
from eval.oracle import OracleArgs, oracle_plan, oracle_prior, oracle_sim
from eval.rollout import GripExecutor, Rollout, score
from eval.settings import GripOverrides, RenderOverrides, SimOverrides, SimSettings, given, load_settings
from policies import cli
from policies.deform_wm.planner import CEM_PICKS

log = logging.getLogger("deform-eval")
SUITE_NUM = 15  # goals per suite: 5 cannot resolve the millimetre differences between planners
RANDOM_SEED_BASE = 2_000_000  # random-baseline grips: seed RANDOM_SEED_BASE + 1000 * goal + draw
OUTPUT_FILES = ("results.json", "results.md", "results.png", "rollouts.rrd", "rollouts.partial.rrd")


@dataclass
class GoalsArgs:
    path: str | None = None  # an existing goal set folder; None: make one into <output_dir>/goals
    # A named goal suite (eval/goals.py): in_horizon (exactly --plan.horizon grips) | ood (4-6 grips)
    # | both (each into <output_dir>/<suite>/, plus quality.md pairing them). None: the spec below.
    suite: str | None = None
    # None: eval.goals.GOAL_DEFAULTS (5 goals of 4-6 grips), or SUITE_NUM goals of the suite;
    # given with --goals.path, it must match the set
    num: int | None = None
    min_grips: int | None = None
    max_grips: int | None = None
    seed_base: int | None = None  # goal k uses seed seed_base + k (held out from training's 0..E-1)

    def resolved(self, horizon: int) -> dict:
        if self.suite is not None:
            given_spec = [k for k in ("min_grips", "max_grips", "seed_base") if getattr(self, k) is not None]
            if given_spec:
                raise ValueError(f"--goals.suite={self.suite} fixes the grips and seeds: drop --goals.{given_spec[0]}")
            suite = goal_suite(self.suite, horizon)
            return {"num": SUITE_NUM if self.num is None else self.num, "min_grips": suite.min_grips,
                    "max_grips": suite.max_grips, "seed_base": suite.seed_base, "suite": suite.name}
        return {k: d if getattr(self, k) is None else getattr(self, k) for k, d in GOAL_DEFAULTS.items()} | {"suite": None}


@dataclass
class PolicyArgs:
    path: str | None = None  # checkpoint folder(s), comma-separated, or repeat --policy.path
    device: str = "cpu"


BF16_CHOICES = {"auto": None, "true": True, "false": False}  # --plan.bf16 -> policy.plan_bf16


@dataclass
class PlanArgs:
    horizon: int | None = None  # grips per rollout (policies and random); None: the first checkpoint's policy.horizon
    samples: int | None = None  # CEM overrides; None: the checkpoint's values
    iterations: int | None = None
    elites: int | None = None
    keep_elites: int | None = None  # policy.cem_keep_elites override: elites that compete again in the next iteration (0: classic CEM)
    # policy.cem_cost override: "final", the latent cost of the last predicted frame; "sum", summed over the
    # horizon's frames, so a plan is also scored by how close each grip gets (MPC's replans then cannot
    # postpone the goal to a horizon that moves with them)
    cost: str | None = None
    cost_pool: int | None = None  # policy.cem_cost_pool override (patch window averaged before the cost)
    cost_levels: int | None = None  # policy.cem_cost_levels override (pyramid of windows pool, 2 pool, ...)
    cost_space: str | None = None  # policy.cem_cost_space override: "latent" | "decoded" (the patch decoder's pixels)
    disagreement_weight: float | None = None  # policy.cem_disagreement_weight override (ensembles)
    # policy.cem_uncertainty_weight override: the predicted variance in the cost (uncertainty_head checkpoints)
    uncertainty_weight: float | None = None
    grad_steps: int | None = None  # policy.cem_grad_steps override: Adam steps on CEM's plan through the model
    grad_lr: float | None = None  # policy.cem_grad_lr override
    grad_starts: int | None = None  # policy.cem_grad_starts override: how many of CEM's elites the steps refine
    grad_noise: float | None = None  # policy.cem_grad_noise override: the steps' cost smoothed over perturbations
    grad_draws: int | None = None  # policy.cem_grad_draws override: how many perturbations
    pick: str | None = None  # policy.cem_pick override: "best" (lowest-cost sample) | "mean" (final elite mean)
    # policy.plan_bf16 override: "auto" (bf16 autocast where this device computes bf16 natively, else
    # fp32; policies/deform_wm/precision.py), "true" or "false"; None: the checkpoint's setting.
    bf16: str | None = None
    # policy.cem_prior override: CEM first scores the training episodes' grip sequences. A checkpoint
    # trained without it reads them from the dataset its train_config.json names.
    prior: bool | None = None
    # The prior's grip sequences from this grip-level dataset's train split instead of the checkpoint's
    # own (needs the prior on): which proposals vs which model, e.g. an augmented dataset's model
    # planning from its source's windows only.
    prior_dataset: str | None = None
    # policy.cem_prior_copies override: also propose derived episodes' windows (deform-augment's copies).
    # Given, the windows are read again from the dataset (--plan.prior_dataset or the training one).
    prior_copies: bool | None = None
    # One method planning with all --policy.path checkpoints together (policies/deform_wm/joint_plan.py):
    # each candidate is scored by every model, relative to its cost of the current state.
    joint: bool = False
    # A name for these planner overrides, added to every policy's method name (deform_wm[learned]+LABEL@run),
    # so runs of the same checkpoints with other planner settings stay apart in results and eval.quality.
    label: str = ""
    seed: int = 0


@dataclass
class RandomArgs:
    draws: int = 3


@dataclass
class EvalConfig:
    output_dir: str = "outputs/eval"
    overwrite: bool = False  # replace an earlier run's results in --output_dir
    policy: PolicyArgs = field(default_factory=PolicyArgs)
    goals: GoalsArgs = field(default_factory=GoalsArgs)
    plan: PlanArgs = field(default_factory=PlanArgs)
    random: RandomArgs = field(default_factory=RandomArgs)
    oracle: OracleArgs = field(default_factory=OracleArgs)  # CEM on the true simulator (expensive, opt-in)
    mpc: bool = False
    # With --mpc: each replan also sees the frames observed and grips executed so far (the last
    # n_history, as the model was trained and as select_action plans), not only the current image.
    mpc_history: bool = False
    # With --mpc: each replan starts CEM from the previous plan's remaining grips (and, with the prior,
    # scores them), so a replan cannot lose a plan it already had, by the model's cost.
    mpc_warm_start: bool = False
    # With --mpc: how many grips to execute in all (default: the plan horizon). Each replan looks
    # min(horizon, grips left) ahead, so a goal made with more grips than the horizon (the ood suite's
    # 4-6) is within reach of the physics; the baselines still make `horizon` grips.
    mpc_grips: int | None = None
    baselines: bool = True
    # Only what is given: the checkpoint's simulator is the base (eval/settings.py).
    sim: SimOverrides = field(default_factory=SimOverrides)
    grip: GripOverrides = field(default_factory=GripOverrides)
    render: RenderOverrides = field(default_factory=RenderOverrides)
    rerun_max_points: int = 2000
    update_cards: bool = True
    executor: str = "local"  # "ray": open-loop rollouts and baselines as Ray tasks (same results; MPC stays here)
    # "local": simulation processes for the goals, the open-loop rollouts and the baselines (None:
    # one per CPU at sim.num_threads each, at most one per two goals; 1: all in this process's
    # simulator). Any count gives the same results; MPC and the oracle stay in this process.
    workers: int | None = None
    ray: RayArgs = field(default_factory=RayArgs)


DEFAULT_HORIZON = 3  # grips per rollout when no checkpoint gives one (baselines only)


# ---- 1. resolve: every input and flag checked before anything is simulated ---------------------
@dataclass
class RunSettings:
    """What the methods need besides the goals and the simulator."""

    horizon: int
    mpc: bool
    random_draws: int
    grip_cfg: object
    mpc_history: bool = False
    mpc_warm_start: bool = False
    mpc_grips: int = 0  # grips MPC executes: --mpc_grips, else the horizon
    progress: Callable[[], None] = lambda: None  # called once per goal and method


@dataclass
class Resolved:
    out_dir: Path
    ckpts: list[Path]
    policies: list
    names: list[str]
    settings: SimSettings
    run: RunSettings
    goal_set: GoalSet | None  # None: made into out_dir/goals by run()
    goals_spec: dict
    workers: int = 1  # simulation processes of the local executor (1: the driver's simulator only)


def checkpoint_step(ckpt: Path) -> tuple[int | None, int | None]:
    """(the training step a pretrained_model folder was saved at, the steps its run was set to), each
    None where the files that say it (training_state/training_step.json, train_config.json) are absent."""
    def read(path: Path, key: str) -> int | None:
        try:
            return int(json.loads(path.read_text())[key])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    return read(ckpt.parent / "training_state" / "training_step.json", "step"), read(ckpt / "train_config.json", "steps")


def resolve_checkpoint(path: str) -> Path:
    """A training output folder, a checkpoints/<step> folder or a pretrained_model folder. A training
    folder means its finished model: while the run trains (or after it stopped early) checkpoints/last
    is an intermediate checkpoint, which is evaluated only when named by its step."""
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            step, steps = checkpoint_step(cand)
            if cand.parent.name == "last" and step is not None and steps is not None and step < steps:
                raise ValueError(
                    f"--policy.path={path}: its checkpoints/last is step {step} of the run's {steps} "
                    f"({cand / 'train_config.json'}): the run is still training or stopped early. Wait for "
                    f"checkpoints/{steps:06d}, or pass {cand.parent.parent / f'{step:06d}'} to evaluate "
                    f"that checkpoint on purpose")
            return cand
    raise FileNotFoundError(
        f"--policy.path={path}: no checkpoint there (expected config.json and model.safetensors in it, "
        f"in {p / 'pretrained_model'}, or in {p / 'checkpoints/last/pretrained_model'})"
    )


def _at_least(flag: str, value, low: int = 1) -> None:
    if value is not None and value < low:
        raise ValueError(f"{flag}={value}: expected >= {low}")


def check_numeric_flags(args: EvalConfig) -> None:
    """Range checks of the overrides that are not a simulator setting (those: SimConfig.validate)."""
    check_plan_args(args.plan)
    _at_least("--random.draws", args.random.draws)
    _at_least("--mpc_grips", args.mpc_grips)
    _at_least("--rerun_max_points", args.rerun_max_points)
    _at_least("--goals.num", args.goals.num)
    _at_least("--goals.min_grips", args.goals.min_grips)
    _at_least("--goals.seed_base", args.goals.seed_base, 0)
    if args.plan.joint and len(split_policy_paths(args)) < 2:
        raise ValueError(f"--plan.joint=true needs at least 2 --policy.path checkpoints, got "
                         f"{len(split_policy_paths(args))}")
    args.oracle.validate()
    spec = args.goals.resolved(args.plan.horizon or DEFAULT_HORIZON)
    if spec["max_grips"] < spec["min_grips"]:
        raise ValueError(f"--goals.max_grips={spec['max_grips']}: expected >= goals.min_grips={spec['min_grips']}")


def check_plan_args(p: PlanArgs) -> None:
    """Range checks of the --plan.* overrides, before any checkpoint is read."""
    for name in ("horizon", "samples", "elites", "cost_pool", "cost_levels"):
        _at_least(f"--plan.{name}", getattr(p, name))
    _at_least("--plan.iterations", p.iterations, 0)
    for flag, value in (("--plan.prior_dataset", p.prior_dataset), ("--plan.prior_copies", p.prior_copies)):
        if value is not None and p.prior is False:
            raise ValueError(f"{flag}={value} with --plan.prior=false: it chooses the prior's proposals; turn the "
                             f"prior on or drop {flag}")
    if p.prior_dataset is not None and not (Path(p.prior_dataset) / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"--plan.prior_dataset={p.prior_dataset}: no meta/info.json (not a grip-level dataset)")
    if p.iterations == 0 and (p.prior is False or p.pick == "mean"):
        raise ValueError(f"--plan.iterations=0 with --plan.prior={p.prior} --plan.pick={p.pick}: 0 iterations "
                         f"executes the prior's best-ranked proposal, so it needs the prior and pick=best")
    if p.label and not re.fullmatch(r"[A-Za-z0-9_.-]+", p.label):
        raise ValueError(f"--plan.label={p.label!r}: expected letters, digits, '_', '.' or '-' only")
    if p.bf16 is not None and str(p.bf16).lower() not in BF16_CHOICES:  # draccus reads true as 'True'
        raise ValueError(f"--plan.bf16={p.bf16!r}: expected one of {tuple(BF16_CHOICES)}")
    if p.pick is not None and p.pick not in CEM_PICKS:
        raise ValueError(f"--plan.pick={p.pick!r}: expected one of {CEM_PICKS}")
    from policies.deform_wm.configuration_deform_wm import CEM_COST_SPACES, CEM_COSTS

    if p.cost is not None and p.cost not in CEM_COSTS:
        raise ValueError(f"--plan.cost={p.cost!r}: expected one of {CEM_COSTS}")
    if p.cost_space is not None and p.cost_space not in CEM_COST_SPACES:
        raise ValueError(f"--plan.cost_space={p.cost_space!r}: expected one of {CEM_COST_SPACES}")
    for flag, value in (("--plan.disagreement_weight", p.disagreement_weight),
                        ("--plan.uncertainty_weight", p.uncertainty_weight)):
        if value is not None and value < 0:
            raise ValueError(f"{flag}={value}: expected >= 0")
    if p.grad_steps is not None and p.grad_steps < 0 or p.grad_lr is not None and not p.grad_lr > 0:
        raise ValueError(f"--plan.grad_steps={p.grad_steps} / --plan.grad_lr={p.grad_lr}: expected steps >= 0 and lr > 0")
    if p.grad_noise is not None and not 0 <= p.grad_noise < float("inf") or p.grad_draws is not None and p.grad_draws < 1:
        raise ValueError(f"--plan.grad_noise={p.grad_noise} / --plan.grad_draws={p.grad_draws}: expected a finite "
                         "noise >= 0 and draws >= 1")
    if p.grad_starts is not None and p.grad_starts < 1:
        raise ValueError(f"--plan.grad_starts={p.grad_starts}: expected >= 1 (CEM's plan and the next best elites)")


def load_policy(ckpt: Path, args: EvalConfig):
    from policies.deform_wm.files import check_safetensors
    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
    from policies.deform_wm.simulator_meta import CHECKPOINT_SIM_FILE

    check_safetensors(ckpt / "model.safetensors")
    policy = DeformWMPolicy.from_pretrained(ckpt)
    if policy.simulator_meta is None:
        raise FileNotFoundError(
            f"{ckpt / CHECKPOINT_SIM_FILE}: missing, so the simulator this policy was trained in is unknown "
            f"(checkpoints from before it was copied there): copy the training dataset's meta/deform_sim.json "
            f"to {ckpt / CHECKPOINT_SIM_FILE}")
    policy.to(args.policy.device).eval()
    return apply_plan_args(policy, ckpt, args.plan)


def apply_plan_args(policy, ckpt: Path, p: PlanArgs):
    """The --plan.* overrides on a loaded policy's planner (deform-eval's and deform-collect's), checked against
    the checkpoint; seeds torch with --plan.seed."""
    import torch

    c = policy.config
    c.cem_samples = c.cem_samples if p.samples is None else p.samples
    c.cem_iterations = c.cem_iterations if p.iterations is None else p.iterations
    c.cem_elites = min(c.cem_elites if p.elites is None else p.elites, c.cem_samples)
    if p.keep_elites is not None:
        c.cem_keep_elites = p.keep_elites
    if not 0 <= c.kept_elites() <= c.cem_elites:
        raise ValueError(f"--plan.keep_elites={c.kept_elites()}: expected 0..elites={c.cem_elites} (of {ckpt})")
    c.cem_cost = c.cem_cost if p.cost is None else p.cost
    c.cem_cost_pool = c.cem_cost_pool if p.cost_pool is None else p.cost_pool
    if not 1 <= c.cem_cost_pool <= c.patches_per_side:
        raise ValueError(f"--plan.cost_pool={c.cem_cost_pool}: expected 1..{c.patches_per_side} "
                         f"(patches per side of {ckpt})")
    c.cem_cost_levels = c.cem_cost_levels if p.cost_levels is None else p.cost_levels
    try:
        c.check_cost_levels()
    except ValueError as e:
        raise ValueError(f"--plan.cost_levels / --plan.cost_pool with {ckpt}: {e}") from None
    if p.cost_space is not None:
        c.cem_cost_space = p.cost_space
        c.check_cost_space()  # as for a config.json with it: the learned encoder with its decoder
    if p.disagreement_weight is not None:
        c.cem_disagreement_weight = p.disagreement_weight
    if p.uncertainty_weight is not None:
        c.cem_uncertainty_weight = p.uncertainty_weight
        try:
            c.check_uncertainty()
        except ValueError as e:
            raise ValueError(f"--plan.uncertainty_weight with {ckpt}: {e}") from None
    c.cem_pick = c.cem_pick if p.pick is None else p.pick
    c.cem_grad_steps = c.cem_grad_steps if p.grad_steps is None else p.grad_steps
    c.cem_grad_lr = c.cem_grad_lr if p.grad_lr is None else p.grad_lr
    c.cem_grad_starts = c.cem_grad_starts if p.grad_starts is None else p.grad_starts
    c.cem_grad_noise = c.cem_grad_noise if p.grad_noise is None else p.grad_noise
    c.cem_grad_draws = c.cem_grad_draws if p.grad_draws is None else p.grad_draws
    if not 1 <= c.cem_grad_starts <= c.cem_elites:
        raise ValueError(f"--plan.grad_starts={c.cem_grad_starts}: expected 1..elites={c.cem_elites} (of {ckpt})")
    if p.bf16 is not None:
        c.plan_bf16 = BF16_CHOICES[str(p.bf16).lower()]
    if p.prior is not None:
        c.cem_prior = p.prior
    c.check_cem_iterations()  # e.g. --plan.iterations=0 with a checkpoint planning without the prior
    if p.prior_copies is not None:
        c.cem_prior_copies = p.prior_copies
    if c.cem_prior and p.prior_dataset is not None:
        from policies.deform_wm.action_prior import grip_windows

        c.cem_prior_actions = grip_windows(p.prior_dataset, None, p.horizon or c.horizon, c.cem_prior_copies)
    elif c.cem_prior:
        stored = None if p.prior_copies is not None else c.cem_prior_actions
        c.cem_prior_actions = prior_windows(ckpt, stored, p.horizon or c.horizon, c.cem_prior_copies)
    elif p.prior_dataset is not None or p.prior_copies is not None:
        flag = "--plan.prior_dataset" if p.prior_dataset is not None else "--plan.prior_copies"
        raise ValueError(f"{flag}: {ckpt} plans without the prior; add --plan.prior=true")
    c.seed = p.seed
    torch.manual_seed(p.seed)
    return policy


def prior_windows(ckpt: Path, stored: list | None, horizon: int, copies: bool = False) -> list:
    """The prior's grip sequences for planning `horizon` grips: the checkpoint's own, unless it stores
    none that long (trained without the prior, or planning more grips than it was trained with), then
    those of its training dataset."""
    if stored is not None and len(stored[0]) >= horizon:
        return stored
    return training_grip_windows(ckpt, horizon, copies)


def training_grip_windows(ckpt: Path, horizon: int, copies: bool = False) -> list:
    """The grip sequences of the episodes a checkpoint was trained on (its train_config.json)."""
    from policies.deform_wm.action_prior import grip_windows

    path = ckpt / "train_config.json"
    try:
        dataset = json.loads(path.read_text())["dataset"]
        root, episodes = dataset["root"], dataset.get("episodes")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--plan.prior=true: {path} does not name the training dataset ({e!r}), and the checkpoint "
                         f"stores no {horizon}-grip policy.cem_prior_actions: retrain with --policy.cem_prior=true "
                         f"(at --policy.horizon={horizon})") from None
    if root is None or not Path(root).is_dir():
        raise FileNotFoundError(f"--plan.prior=true: the training dataset {root!r} named by {path} is not there "
                                f"(run deform-eval from the folder it was trained in, or retrain with "
                                f"--policy.cem_prior=true so the checkpoint keeps the sequences)")
    return grip_windows(root, episodes, horizon, copies)


def policy_image_size(policy, ckpt: Path) -> int:
    feat = policy.config.input_features.get(policy.config.image_key)
    if feat is None:
        raise ValueError(f"{ckpt / 'config.json'}: input_features has no {policy.config.image_key!r}")
    return int(feat.shape[-1])


def method_names(ckpts: list[Path], policies, label: str = "") -> list[str]:
    names = [f"deform_wm[{p.config.encoder}]" + (f"+{label}" if label else "") for p in policies]
    if len(set(names)) < len(names):  # two checkpoints with the same encoder: add the run folder
        names = [f"{n}@{_run_name(c)}" for n, c in zip(names, ckpts, strict=True)]
    return names


def _run_name(ckpt: Path) -> str:
    parts = ckpt.resolve().parts
    return parts[-4] if len(parts) >= 4 and parts[-3] == "checkpoints" else ckpt.resolve().parent.name


def split_policy_paths(args: EvalConfig) -> list[str]:
    if not args.policy.path:
        return []
    return [p for p in str(args.policy.path).strip("[]").split(",") if p.strip()]


def check_output_dir(out_dir: Path, overwrite: bool, goals_given: bool) -> None:
    """Refuse to replace an earlier run's files; with --overwrite, remove them first so the folder
    never mixes two runs (results.json is written last: its presence means a complete run)."""
    old = [n for n in OUTPUT_FILES if (out_dir / n).exists()]
    if old and not overwrite:
        raise FileExistsError(f"--output_dir={out_dir} holds an earlier evaluation ({', '.join(old)}): "
                              f"pass --overwrite=true to replace it, or choose another --output_dir")
    if not goals_given and (out_dir / "goals").exists():
        raise FileExistsError(f"{out_dir / 'goals'} exists: pass --goals.path={out_dir / 'goals'} to reuse it, "
                              f"or another --output_dir")
    probe = out_dir if out_dir.exists() else next(p for p in out_dir.parents if p.exists())
    if not os.access(probe, os.W_OK):
        raise PermissionError(f"--output_dir={out_dir}: {probe} is not writable")


def check_cards_writable(ckpts: list[Path]) -> None:
    for ckpt in ckpts:
        card = ckpt / "README.md"
        if not os.access(ckpt, os.W_OK) or (card.exists() and not os.access(card, os.W_OK)):
            raise PermissionError(f"{card}: not writable, so the evaluation cannot go into the model card; "
                                  f"pass --update_cards=false (the results still go to --output_dir)")


def resolve(args: EvalConfig) -> Resolved:
    check_numeric_flags(args)
    check_executor(args.executor, args.ray)
    _at_least("--workers", args.workers)
    out_dir = Path(args.output_dir)
    ckpts = [resolve_checkpoint(p) for p in split_policy_paths(args)]
    if not ckpts and not args.baselines:
        raise ValueError("nothing to evaluate: give --policy.path or leave --baselines=true")
    for flag in ("mpc_history", "mpc_warm_start", "mpc_grips"):
        if (value := getattr(args, flag)) and not args.mpc:
            raise ValueError(f"--{flag}={str(value).lower()} changes MPC's replans, but --mpc=false (open loop "
                             f"plans once): pass --mpc=true as well, or drop --{flag}")
    if not ckpts:
        log.warning("no --policy.path given: evaluating the baselines only (noop, random, replay)")
    check_output_dir(out_dir, args.overwrite, args.goals.path is not None)
    if args.update_cards:
        check_cards_writable(ckpts)
    goal_set = GoalSet.load(args.goals.path) if args.goals.path else None
    if goal_set is not None:
        for key in ("num", "min_grips", "max_grips", "seed_base"):
            stored = len(goal_set) if key == "num" else getattr(goal_set, key)
            value = getattr(args.goals, key)
            if value is not None and value != stored:
                raise ValueError(f"--goals.{key}={value} but the goal set {args.goals.path} has {key}={stored}: "
                                 f"drop the flag, or omit --goals.path to make a new set")
    policies = [load_policy(c, args) for c in ckpts]
    overrides = {"sim": given(args.sim), "grip": given(args.grip), "render": given(args.render)}
    settings = load_settings([p.simulator_meta for p in policies], goal_set, str(args.goals.path), overrides)
    for c, p in zip(ckpts, policies, strict=True):
        size = policy_image_size(p, c)
        if size != settings.render.out_size:
            raise ValueError(f"{c}: the policy was trained on {size}px images ({p.config.image_key}), but the "
                             f"evaluation renders {settings.render.out_size}px (render.out_size): they must match")
    horizon = args.plan.horizon or (policies[0].config.horizon if policies else DEFAULT_HORIZON)
    run = RunSettings(horizon, args.mpc, args.random.draws, settings.grip, args.mpc_history, args.mpc_warm_start,
                      args.mpc_grips or horizon)
    spec = args.goals.resolved(horizon)
    if goal_set is not None and spec["suite"] is not None:
        for key in ("min_grips", "max_grips", "seed_base"):
            if getattr(goal_set, key) != spec[key]:
                raise ValueError(f"--goals.path={args.goals.path} has {key}={getattr(goal_set, key)}, but the "
                                 f"{spec['suite']} suite at horizon {horizon} has {key}={spec[key]}")
    return Resolved(out_dir, ckpts, policies, method_names(ckpts, policies, args.plan.label), settings, run, goal_set,
                    spec, local_workers(args, settings.sim, len(goal_set) if goal_set else spec["num"]))


def local_workers(args: EvalConfig, sim_cfg, n_goals: int) -> int:
    """--workers (never more than the most rollouts run at once: the random baseline's goals x
    draws), or eval.executors.default_workers."""
    if args.executor != "local":
        return 1
    if args.workers is None:
        workers = default_workers(sim_cfg, n_goals)
    else:
        workers = min(args.workers, n_goals * (args.random.draws if args.baselines else 1))
    if workers > 1:
        log.info("goals, open-loop rollouts and baselines simulated in %d worker processes (--workers)", workers)
    return workers


# ---- 2. methods: (goal set, executor, settings) -> one GoalRun per goal --------------------------
@dataclass
class GoalRun:
    rollout: Rollout
    plan_time_s: float | None = None
    final_latent_cost: float | None = None
    plans: list = field(default_factory=list)  # (grip index, CEM cost per iteration), for the recording
    draws: list[Rollout] = field(default_factory=list)  # several draws (random): rollout is draws[0]
    extra: dict = field(default_factory=dict)  # more of results.json's per-goal entry (the oracle's search)


@dataclass
class Method:
    name: str
    run: Callable[[GoalSet, GripExecutor, RunSettings], list[GoalRun]]
    describe: dict  # what results.json says about it besides the numbers


def policy_method(name: str, ckpt: Path, policy, horizon: int) -> Method:
    def run(goal_set: GoalSet, executor: GripExecutor, s: RunSettings) -> list[GoalRun]:
        return (plan_mpc if s.mpc else plan_open_loop)(policy, name, goal_set, executor, s)

    c = policy.config
    step, steps = checkpoint_step(ckpt)
    return Method(name, run, {"kind": "policy", "checkpoint": str(ckpt), "step": step, "steps": steps,
                              "encoder": c.encoder, "cem": planner_settings(c, horizon, policy.device)})


def planner_settings(c, horizon: int, device) -> dict:
    """Every setting of the policy's planner, as results.json records it: eval.quality refuses to merge
    two results under one method name that differ in any of them."""
    from policies.deform_wm.precision import use_bf16

    prior = c.cem_prior_actions if c.cem_prior else []
    return {"samples": c.cem_samples, "iterations": c.cem_iterations, "elites": c.cem_elites,
            "keep_elites": c.kept_elites(), "horizon": horizon,
            "init_std": c.cem_init_std, "min_std": c.cem_min_std, "momentum": c.cem_momentum, "cost": c.cem_cost,
            "pick": c.cem_pick, "cost_pool": c.cem_cost_pool, "cost_levels": c.cem_cost_levels,
            "cost_space": c.cem_cost_space, "disagreement_weight": c.cem_disagreement_weight,
            "uncertainty_weight": c.cem_uncertainty_weight, "prior": len(prior),
            **({"grad_steps": c.cem_grad_steps, "grad_lr": c.cem_grad_lr} if c.cem_grad_steps else {}),
            **({"grad_starts": c.cem_grad_starts} if c.cem_grad_steps and c.cem_grad_starts > 1 else {}),
            **({"grad_noise": c.cem_grad_noise, "grad_draws": c.cem_grad_draws}
               if c.cem_grad_steps and c.cem_grad_noise else {}),
            "prior_digest": hashlib.sha1(json.dumps(prior).encode()).hexdigest()[:12] if prior else None,
            "bf16": use_bf16(device, c.plan_bf16, "plan_bf16")}


def joint_method(ckpts: list[Path], policies, horizon: int, label: str = "") -> Method:
    from eval.quality import config_name
    from policies.deform_wm.joint_plan import JointPlanner

    run = config_name(_run_name(ckpts[0]))  # one configuration's seeds: its name without the seed suffix
    name = f"deform_wm[{policies[0].config.encoder}]+joint" + (f"+{label}" if label else "") + f"@{run}"
    m = policy_method(name, ckpts[0], JointPlanner(policies), horizon)
    m.describe = m.describe | {"kind": "joint", "checkpoints": [str(c) for c in ckpts]}
    del m.describe["checkpoint"]
    return m


def plan_open_loop(policy, name, goal_set, executor, s: RunSettings) -> list[GoalRun]:
    """One batched CEM plan for all goals from the untouched cube, then execute each."""
    goals = goal_set.goals
    start = executor.start().start_image
    acts, info = policy.plan(np.stack([start] * len(goals)), np.stack([g.image_224 for g in goals]), s.horizon,
                             progress=f"{name}: planning {len(goals)} goals")
    share = info["plan_time_s"] / len(goals)  # one batched plan: each goal's share of its time
    rollouts = executor.run_many([(acts[k], f"{name}, goal {g.index}") for k, g in enumerate(goals)])
    runs = []
    for k, ro in enumerate(rollouts):
        runs.append(GoalRun(ro, share, float(info["final_cost"][k]), [(1, info["cem_costs"][k])]))
        s.progress()
    return runs


def plan_mpc(policy, name, goal_set, executor, s: RunSettings) -> list[GoalRun]:
    """Replan after every grip over the remaining grips (the horizon shrinks, so every method makes
    `horizon` grips; with s.mpc_grips, that many grips, each replan looking min(horizon, grips left)
    ahead), all goals in one batched CEM call per grip, as open loop plans them: the first plan is
    open loop's own (the same inputs and draws), so MPC - open loop is the replanning alone.
    Each goal's simulator state is kept as a snapshot between its grips (restore + the same grips is
    bit-identical). With s.mpc_history the replans see the frames and grips so far, with
    s.mpc_warm_start they start from the previous plan's remaining grips (then the box centre, where
    CEM starts without it, for a grip the previous plan did not reach)."""
    goals, sim, n_grips = goal_set.goals, executor.sim, s.mpc_grips
    centre = (np.asarray(policy.config.action_low) + np.asarray(policy.config.action_high)) / 2
    runs, states = [], []
    for _ in goals:
        runs.append(GoalRun(executor.start(), 0.0))
        states.append(sim.snapshot())
    goal_images, acts = np.stack([g.image_224 for g in goals]), None
    for j in range(n_grips):
        rollouts, replan, ahead = [r.rollout for r in runs], {}, min(s.horizon, n_grips - j)
        if s.mpc_history and j:  # the frames before the current one, the grip after each
            replan["history_images"] = np.stack([[ro.start_image] + [gr.image for gr in ro.grips[:-1]] for ro in rollouts])
            replan["history_actions"] = np.stack([[gr.action for gr in ro.grips] for ro in rollouts]).astype(np.float32)
        if s.mpc_warm_start and acts is not None:
            rest = acts[:, 1:ahead + 1]
            pad = np.broadcast_to(centre, (len(goals), ahead - rest.shape[1], len(centre)))
            replan["init_actions"] = np.concatenate([rest, pad], axis=1).astype(np.float32)
        acts, info = policy.plan(np.stack([ro.final_image for ro in rollouts]), goal_images, ahead, **replan,
                                 progress=f"{name}: planning grip {j + 1}/{n_grips} of {len(goals)} goals")
        for k, (g, run) in enumerate(zip(goals, runs, strict=True)):
            run.plan_time_s += info["plan_time_s"] / len(goals)  # one batched plan: each goal's share
            run.final_latent_cost = float(info["final_cost"][k])
            run.plans.append((j + 1, info["cem_costs"][k]))
            sim.restore(states[k])
            executor.grip(run.rollout, acts[k, 0], where=f"{name}, goal {g.index}, grip {j + 1}")
            states[k] = sim.snapshot()
            if j == n_grips - 1:
                s.progress()
    return runs


def _each(rollouts, s: RunSettings) -> list[GoalRun]:
    runs = []
    for ro in rollouts:
        runs.append(GoalRun(ro))
        s.progress()
    return runs


def noop(goal_set, executor, s: RunSettings) -> list[GoalRun]:
    return _each(executor.run_many([([], f"noop, goal {g.index}") for g in goal_set.goals]), s)


def random_grips(goal_set, executor, s: RunSettings) -> list[GoalRun]:
    from deform_dataset.episodes import sample_grip

    jobs = []
    for g in goal_set.goals:
        for d in range(s.random_draws):
            rng = np.random.default_rng(RANDOM_SEED_BASE + 1000 * g.seed + d)
            actions = np.stack([action_array(sample_grip(rng, s.grip_cfg)) for _ in range(s.horizon)])
            jobs.append((actions, f"random draw {d}, goal {g.index}"))
    rollouts, runs = executor.run_many(jobs), []
    for k in range(len(goal_set)):
        draws = rollouts[k * s.random_draws : (k + 1) * s.random_draws]
        runs.append(GoalRun(draws[0], draws=draws))  # the recording and the figure show draw 0
        s.progress()
    return runs


def replay(goal_set, executor, s: RunSettings) -> list[GoalRun]:
    return _each(executor.run_many([(g.actions, f"replay, goal {g.index}") for g in goal_set.goals]), s)


def oracle_method(args: OracleArgs) -> Method:
    """CEM on the true simulator from the untouched cube (eval/oracle.py): the upper bound."""
    def run(goal_set, executor, s: RunSettings) -> list[GoalRun]:
        runs = []
        ex = executor.sim
        search = oracle_sim(ex.cfg, ex.grip_cfg, ex.renderer.cfg, args)  # candidates in batches; plans run on `ex`
        prior = oracle_prior(args, s.horizon)
        for g in goal_set.goals:
            executor.start()
            t0 = time.perf_counter()
            res = oracle_plan(search, ex.snapshot(), g.particles, s.horizon, args, prior=prior)
            runs.append(GoalRun(executor.run(res["actions"], where=f"oracle, goal {g.index}"),
                                time.perf_counter() - t0, plans=[(1, res["cem_costs"])],
                                extra={"cem_costs": res["cem_costs"].tolist(), "prior_cost": res["prior_cost"],
                                       "grips_simulated": res["grips_simulated"]}))
            s.progress()
        return runs

    return Method("oracle", run, {"kind": "oracle", "cem": {"samples": args.samples, "iterations": args.iterations,
                                                            "elites": args.elites, "keep_elites": args.kept_elites(),
                                                            "seed": args.seed},
                                             "scenes": min(args.scenes, args.samples), "prior": args.prior})


def baselines(random_draws: int) -> list[Method]:
    return [Method("noop", noop, {"kind": "noop"}),
            Method("random", random_grips, {"kind": "random", "draws": random_draws}),
            Method("replay", replay, {"kind": "replay"})]


# ---- scoring and one suite ---------------------------------------------------------------------
def per_goal_entry(goal, ro: Rollout, scores: list[dict], plan_time=None, latent_cost=None) -> dict:
    final = scores[-1]
    return {"goal": goal.index, "seed": goal.seed, "chamfer_sq": final["chamfer_sq"], "chamfer_l2": final["chamfer_l2"],
            "image_mse": final["image_mse"], "plan_time_s": plan_time, "final_latent_cost": latent_cost,
            "actions": [g.action.tolist() for g in ro.grips],
            "chamfer_l2_per_grip": [m["chamfer_l2"] for m in scores]}


def goal_result(goal, run: GoalRun) -> tuple[dict, list[dict]]:
    """results.json's entry for one goal, and the per-state scores of the recorded rollout."""
    scores = score(run.rollout, goal)
    entry = per_goal_entry(goal, run.rollout, scores, run.plan_time_s, run.final_latent_cost)
    if run.draws:
        draws = [per_goal_entry(goal, ro, score(ro, goal)) for ro in run.draws]
        mean = {k: float(np.mean([e[k] for e in draws])) for k in SHAPE_METRICS}
        entry = draws[0] | mean | {"draws": [{k: e[k] for k in mean} | {"actions": e["actions"]} for e in draws]}
    return entry | run.extra, scores


def log_rollout(recorder, method: str, goal, run: GoalRun, scores: list[dict]) -> None:
    ro = run.rollout
    root = recorder.begin_rollout(method, goal.index, goal.image_224, goal.particles, ro.start_image,
                                  ro.start_particles, scores[0])
    for grip_index, costs in run.plans:
        recorder.log_plan(root, grip_index, costs)
    for j, (g, m) in enumerate(zip(ro.grips, scores[1:], strict=True)):
        recorder.log_grip(root, j + 1, g.image, g.particles, g.fingers, g.action, m)
    recorder.end_rollout()


def run_suite(methods: list[Method], goal_set: GoalSet, executor: GripExecutor, s: RunSettings,
              recorder) -> tuple[dict, dict]:
    """Every method on every goal of one goal set -> (results.json's "methods", final images)."""
    out, finals = {}, {}
    for m in methods:
        runs = m.run(goal_set, executor, s)
        per_goal = []
        for g, run in zip(goal_set.goals, runs, strict=True):
            entry, scores = goal_result(g, run)
            log_rollout(recorder, m.name, g, run, scores)
            per_goal.append(entry)
        mean, std = report.summarize(per_goal)
        out[m.name] = m.describe | {"mean": mean, "std": std, "per_goal": per_goal}
        finals[m.name] = [run.rollout.final_image for run in runs]
    return out, finals


def goal_set_summary(goal_set: GoalSet, path: Path) -> dict:
    return {"path": str(path), "seeds": [g.seed for g in goal_set.goals],
            "num_grips": [len(g.actions) for g in goal_set.goals], "min_grips": goal_set.min_grips,
            "max_grips": goal_set.max_grips, "n_particles": goal_set.n_particles}


# ---- 3. reports ----------------------------------------------------------------------------------
def write_reports(out_dir: Path, results: dict, goal_set: GoalSet, finals: dict) -> None:
    """The figure and the markdown first, results.json last: a results.json means a complete run."""
    report.make_figure(out_dir / "results.png", [g.image_224 for g in goal_set.goals], finals, results)
    report.write_results_md(out_dir / "results.md", results)
    report.write_results_json(out_dir / "results.json", results)


def update_cards(ckpts: list[Path], results: dict, goal_set: GoalSet, mpc: bool) -> None:
    table = report.results_table(results)
    for ckpt in ckpts:
        try:
            kind = {"in_horizon": "in-horizon", None: "out-of-distribution"}.get(results["goal_set"].get("suite"),
                                                                              results["goal_set"].get("suite"))
            update_model_card(ckpt, f"Goal reaching on {len(goal_set)} {kind} goals "
                                    f"({goal_set.min_grips}-{goal_set.max_grips} grips; seeds {results['goal_set']['seeds']}), "
                                    f"{'MPC' if mpc else 'open loop'}, written by deform-eval:\n\n{table}\n")
        except OSError as e:  # the results are already written: a card is not worth losing them
            log.error("could not update the model card in %s (%s); the results are in results.json", ckpt, e)


# ---- main ----------------------------------------------------------------------------------------
def run(args: EvalConfig) -> dict:
    from deform_dataset.sim import PlasticineSim

    t_start = time.perf_counter()
    r = resolve(args)
    st = r.settings
    log.info("simulator settings from %s", st.source)
    out_dir = r.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in OUTPUT_FILES:  # --overwrite: the earlier run's files go before any new one appears
        (out_dir / name).unlink(missing_ok=True)

    sim = PlasticineSim(st.sim, st.grip, st.render)
    with make_executor(args.executor, args.ray, r.workers, sim, (st.sim, st.grip, st.render),
                       st.render.out_size) as executor:
        return evaluate(args, r, executor, t_start)


def evaluate(args: EvalConfig, r: Resolved, executor: GripExecutor, t_start: float) -> dict:
    from tqdm import tqdm

    from eval.rerun_log import RolloutRecorder

    st, out_dir = r.settings, r.out_dir
    goal_set, goals_path = r.goal_set, Path(args.goals.path) if args.goals.path else None
    if goal_set is None:
        spec = r.goals_spec
        with tqdm(total=spec["num"], desc="making goals", unit="goal") as goal_bar:
            goal_set = make_goal_set(executor.sim, st.sim, st.grip, st.render, spec["num"], spec["min_grips"],
                                     spec["max_grips"], spec["seed_base"], progress=lambda k: goal_bar.update(1),
                                     executor=executor)
        goals_path = goal_set.save(out_dir / "goals")

    if args.plan.joint:
        methods = [joint_method(r.ckpts, r.policies, r.run.horizon, args.plan.label)]
    else:
        methods = [policy_method(n, c, p, r.run.horizon) for n, c, p in zip(r.names, r.ckpts, r.policies, strict=True)]
    if args.baselines:
        methods += baselines(args.random.draws)
    if args.oracle.enabled:
        methods.append(oracle_method(args.oracle))
    # Written as rollouts.partial.rrd (flushed after every method, so a crash keeps what finished)
    # and renamed when complete: a rollouts.rrd is always a whole recording.
    recorder = RolloutRecorder(out_dir / "rollouts.partial.rrd", [m.name for m in methods], len(goal_set),
                               st.sim.n_particles, max_points=args.rerun_max_points,
                               recording_id=f"deform_wm_eval-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
    bar = tqdm(total=len(goal_set) * len(methods), desc="goals x methods", unit="rollout")
    r.run.progress = lambda: bar.update(1)
    try:
        per_method, finals = run_suite(methods, goal_set, executor, r.run, recorder)
    finally:
        bar.close()
        recorder.close()
    os.replace(recorder.path, out_dir / "rollouts.rrd")

    results = {
        "config": {"policy_paths": [str(c) for c in r.ckpts], "mpc": args.mpc, "horizon": r.run.horizon,
                   **({"mpc_history": args.mpc_history, "mpc_warm_start": args.mpc_warm_start,
                       "mpc_grips": r.run.mpc_grips} if args.mpc else {}),
                   "random_draws": args.random.draws, "image_size": st.render.out_size,
                   "plan_seed": args.plan.seed, "settings_source": st.source,
                   "sim": plain_dict(st.sim), "grip": plain_dict(st.grip), "render": plain_dict(st.render)},
        "goal_set": goal_set_summary(goal_set, goals_path) | {"suite": r.goals_spec["suite"]},
        "methods": per_method,
        "wall_time_s": time.perf_counter() - t_start,
    }
    write_reports(out_dir, results, goal_set, finals)
    if args.update_cards:
        update_cards(r.ckpts, results, goal_set, args.mpc)
    return results


def parse_args(argv: list[str]) -> EvalConfig:
    # Several --policy.path flags -> one comma-separated value (draccus keeps only the last).
    paths = [a.split("=", 1)[1] for a in argv if a.startswith("--policy.path=")]
    argv = [a for a in argv if not a.startswith("--policy.path=")] + ([f"--policy.path={','.join(paths)}"] if paths else [])
    return cli.parse(EvalConfig, argv)


def run_suites(args: EvalConfig) -> dict:
    """--goals.suite=both: each suite a complete evaluation in <output_dir>/<suite>/ (with --goals.path,
    <path>/<suite>/goals), then <output_dir>/quality.md pairs them (eval/quality.py)."""
    import copy

    from eval.quality import collect_by_suite, per_goal_table, plot_traces, quality_table

    out, by_suite = Path(args.output_dir), {}
    for name in SUITE_NAMES:
        sub = copy.deepcopy(args)
        sub.output_dir, sub.goals.suite = str(out / name), name
        sub.goals.path = str(Path(args.goals.path) / name / "goals") if args.goals.path else None
        by_suite[name] = run(sub)
    suites = collect_by_suite([r | {"_source": str(out / n / "results.json")} for n, r in by_suite.items()])
    (out / "quality.md").write_text(quality_table(suites) + "\n" + per_goal_table(suites) + "\n")
    plot_traces(suites, out / "quality.png")  # when an oracle ran: its search per goal beside the models
    return by_suite


def show_info_logs() -> None:
    """deform-eval's, the simulator's and the policy's INFO lines on stderr. basicConfig alone did
    nothing: LeRobot logs through the root logger while it is imported, which configures the root
    at WARNING first (so `simulator settings from ...` never showed); only our loggers are raised,
    not every library's."""
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")  # root stays at WARNING either way
    for name in (log.name, "deform_dataset", "policies"):
        logging.getLogger(name).setLevel(logging.INFO)


def run_cli(argv: list[str]) -> dict:
    """deform-eval with these arguments; returns the results (what results.json holds; with
    --goals.suite=both, {suite: results})."""
    show_info_logs()
    args = parse_args(list(argv))
    if args.goals.suite == "both":
        by_suite = run_suites(args)
        for name, results in by_suite.items():
            print(f"\n## {name}\n" + report.results_table(results))
        print((Path(args.output_dir) / "quality.md").read_text())
        return by_suite
    results = run(args)
    print(report.results_table(results))
    print(f"wrote {Path(args.output_dir).resolve()}/results.{{json,md,png}} and rollouts.rrd "
          f"({results['wall_time_s']:.0f} s); open the recording with: rerun --bind 127.0.0.1 {Path(args.output_dir) / 'rollouts.rrd'}")
    return results


def main() -> None:
    from deform_dataset.sim import SimulationError

    cli.run_main("deform-eval", run_cli, sys.argv[1:], user_errors=(*cli.USER_ERRORS, SimulationError),
                 interrupted="interrupted; no results were written, re-run the command")


if __name__ == "__main__":
    main()
