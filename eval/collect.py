"""deform-collect: on-policy data (DAgger-style). Plan toward goals from collection seeds with a
checkpoint, execute the plans in the simulator, and write a new dataset = the training dataset's
episodes + the executed ones, as ordinary LeRobot episodes that deform-train reads unchanged.

    deform-collect --policy.path=outputs/train/learned --dataset.root=outputs/datasets/plasticine_grips \
        --output_root=outputs/datasets/plasticine_grips_r1 --goals.num=50

It targets the measured failure (CEM picks grips whose consequences the model gets wrong): the
model learns the consequences of the grips its planner likes. Goals come from COLLECT_SEED_BASE +
k (`--goals.seed_base`), never an evaluation seed; the executed episode k is recorded exactly like
an exported episode (the same simulate_episode and writer), seed = its goal's seed.

The new dataset: the source's episodes first (copied by LeRobot's aggregate_datasets, videos not
re-encoded), then the collected ones; splits train = the source's train + the collected episodes,
val = the source's val (unchanged, so validation curves stay comparable); particles/ renumbered;
meta/deform_sim.json keeps the source's settings and adds "collected" (checkpoint, goal seeds) and
"interaction" (simulated grips used for training, and their minutes at grip.steps / episode.fps).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import draccus
import numpy as np

from deform_dataset.append import append_episodes, format_ranges, interaction, parse_ranges  # noqa: F401 (eval.collect's API)
from deform_dataset.export import SIM_META, ExportConfig, episode_file, write_datasets
from eval.evaluate import PlanArgs, check_plan_args
from eval.executors import default_workers, make_executor
from eval.goals import COLLECT_SEED_BASE, GOAL_SEED_BASE, GoalSet, make_goal_set
from eval.settings import config_from_dict


@dataclass
class CollectGoals:
    path: str | None = None  # reuse a saved goal set (e.g. the same goals for every training seed)
    num: int = 50
    min_grips: int = 3  # 3..6: the in-horizon and the ood suites' grip counts
    max_grips: int = 6
    seed_base: int = COLLECT_SEED_BASE


@dataclass
class CollectPolicy:
    path: str | None = None
    device: str = "cpu"


@dataclass
class CollectDataset:
    root: str | None = None  # the training dataset (grip-level) whose episodes come first
    repo_id: str | None = None  # default: local/<output_root's name>


@dataclass
class CollectConfig:
    output_root: str | None = None
    policy: CollectPolicy = field(default_factory=CollectPolicy)
    dataset: CollectDataset = field(default_factory=CollectDataset)
    goals: CollectGoals = field(default_factory=CollectGoals)
    plan_seed: int = 0
    # deform-eval's planner overrides (--plan.prior, --plan.keep_elites, --plan.grad_steps, ...), so the
    # plans collected are the ones an evaluation with the same flags executes; None: the checkpoint's.
    plan: PlanArgs = field(default_factory=PlanArgs)
    overwrite: bool = False
    # simulation processes for the goals and the executed plans (None: one per CPU with at least two
    # goals each, as deform-eval's --workers; 1: this process's simulator). The same episodes for any count.
    workers: int | None = None

    def validate(self) -> None:
        for name, value in (("--output_root", self.output_root), ("--policy.path", self.policy.path),
                            ("--dataset.root", self.dataset.root)):
            if not value:
                raise ValueError(f"{name} is required")
        if self.goals.num < 1:
            raise ValueError(f"--goals.num={self.goals.num}: expected >= 1")
        if self.goals.seed_base < COLLECT_SEED_BASE or self.goals.seed_base + self.goals.num > GOAL_SEED_BASE:
            raise ValueError(f"--goals.seed_base={self.goals.seed_base} with --goals.num={self.goals.num}: collection seeds "
                             f"must lie in [{COLLECT_SEED_BASE}, {GOAL_SEED_BASE}), below every evaluation seed")
        check_plan_args(self.plan)
        if self.plan.joint or self.plan.label or self.plan.seed:
            raise ValueError("--plan.joint / --plan.label / --plan.seed: deform-collect plans with one checkpoint "
                             "and its planner seed is --plan_seed")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"--workers={self.workers}: expected >= 1 (or leave it out: one per CPU)")
        if not 1 <= self.goals.min_grips <= self.goals.max_grips:
            raise ValueError(f"--goals.min_grips={self.goals.min_grips}, --goals.max_grips={self.goals.max_grips}: "
                             f"expected 1 <= min <= max")


def collect(cfg: CollectConfig) -> dict:
    from deform_dataset.sim import PlasticineSim
    from eval.evaluate import apply_plan_args, resolve_checkpoint
    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    cfg.validate()
    src, out = Path(cfg.dataset.root), Path(cfg.output_root)
    if out.exists() and any(out.iterdir()) and not cfg.overwrite:
        raise FileExistsError(f"--output_root={out} exists and is not empty; pass --overwrite=true to replace it")
    if not (src / SIM_META).is_file():
        raise FileNotFoundError(f"--dataset.root={src}: no {SIM_META} (not a deform-export dataset)")
    meta = json.loads((src / SIM_META).read_text())
    export_cfg = config_from_dict(ExportConfig, {k: v for k, v in meta["export"].items()}, f"{src / SIM_META}: export")
    ckpt = resolve_checkpoint(cfg.policy.path)
    policy = DeformWMPolicy.from_pretrained(ckpt).to(cfg.policy.device).eval()
    apply_plan_args(policy, ckpt, replace(cfg.plan, seed=cfg.plan_seed))  # also seeds the planner and torch
    horizon = cfg.plan.horizon or policy.config.horizon

    staging = out.with_name(f".{out.name}.staging")
    if staging.exists():
        shutil.rmtree(staging)
    (staging / "episodes").mkdir(parents=True)
    g = cfg.goals
    goal_set = load_collection_goals(g.path, export_cfg) if g.path else None
    if goal_set is not None:
        g.num = len(goal_set)
    sim = PlasticineSim(export_cfg.sim, export_cfg.grip, export_cfg.render)
    workers = cfg.workers or default_workers(export_cfg.sim, g.num)
    with make_executor("local", None, workers, sim, (export_cfg.sim, export_cfg.grip, export_cfg.render),
                       export_cfg.render.out_size) as executor:
        if goal_set is None:
            goal_set = make_goal_set(sim, export_cfg.sim, export_cfg.grip, export_cfg.render, g.num, g.min_grips,
                                     g.max_grips, g.seed_base, executor=executor)
        return plan_and_execute(cfg, policy, ckpt, horizon, export_cfg, goal_set, executor, src, out, staging)


def load_collection_goals(path: str, export_cfg) -> GoalSet:
    goal_set = GoalSet.load(path)
    goal_set.check_compatible(export_cfg.sim, export_cfg.grip, export_cfg.render, path)
    if min(x.seed for x in goal_set.goals) < COLLECT_SEED_BASE or max(x.seed for x in goal_set.goals) >= GOAL_SEED_BASE:
        raise ValueError(f"--goals.path={path}: seeds {[x.seed for x in goal_set.goals]} are outside the collection "
                         f"range [{COLLECT_SEED_BASE}, {GOAL_SEED_BASE}): evaluation goals must never train the model")
    return goal_set


def plan_and_execute(cfg, policy, ckpt, horizon, export_cfg, goal_set, executor, src, out, staging) -> dict:
    """One CEM call for every goal, then each plan executed and recorded as an episode, appended to the source."""
    from eval.evaluate import planner_settings

    sim = executor.sim
    sim.reset()
    from deform_dataset.render import downsample

    start = downsample(sim.render(), export_cfg.render.out_size)
    # One batched CEM call for every goal (as deform-eval's open loop): minutes, so its settings go first.
    print(f"deform-collect: planning {len(goal_set)} goals in one CEM call ({policy.config.cem_samples} samples x "
          f"{policy.config.cem_iterations} iterations, {policy.config.cem_grad_steps} gradient steps)...",
          file=sys.stderr, flush=True)
    actions, info = policy.plan(np.stack([start] * len(goal_set)), np.stack([x.image_224 for x in goal_set.goals]),
                                horizon, progress="planning")
    print(f"deform-collect: planned in {info['plan_time_s']:.0f} s", file=sys.stderr, flush=True)
    from tqdm import tqdm

    jobs = [(goal.seed, actions[k].astype(np.float64), export_cfg.render, f"collected episode {k} (goal seed {goal.seed})",
             episode_file(staging / "episodes", k)) for k, goal in enumerate(goal_set.goals)]
    for _ in tqdm(executor.imap(collected_episode, jobs), total=len(jobs), desc="executing plans", unit="ep"):
        pass

    part = ExportConfig(**{**{f: getattr(export_cfg, f) for f in ("sim", "grip", "render", "episode", "vcodec")},
                           "root": staging / "collected", "repo_id": f"local/{out.name}_collected", "episodes": len(goal_set),
                           "val_episodes": 0, "grips": horizon, "frames": False})
    write_datasets(part, staging / "episodes", staging / "collected", None)
    provenance = {"checkpoint": str(ckpt), "goal_seeds": [x.seed for x in goal_set.goals],
                  "goal_grips": [len(x.actions) for x in goal_set.goals], "plan_seed": cfg.plan_seed,
                  "planner": planner_settings(policy.config, horizon, cfg.policy.device)}
    summary = append_episodes(src, staging / "collected", out, provenance, cfg.dataset.repo_id)
    shutil.rmtree(staging)
    return summary


def collected_episode(executor, seed: int, actions: np.ndarray, render_cfg, where: str, path: Path) -> None:
    """Execute one plan as an exported episode is simulated, into `path` (in a worker process or here)."""
    from deform_dataset.episodes import simulate_episode

    ep = simulate_episode(executor.sim, seed, len(actions), render_cfg, actions=actions, where=where)
    np.savez(path, **ep.arrays())


def main() -> None:
    cfg = draccus.parse(config_class=CollectConfig, args=sys.argv[1:])
    t0 = time.time()
    try:
        summary = collect(cfg)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        raise SystemExit(f"deform-collect: error: {e}") from None
    print(f"collected {summary['collected']} on-policy episodes in {time.time() - t0:.0f} s: {summary['root']} "
          f"({summary['episodes']} episodes; train split: {summary['train_grips']} grips = "
          f"{summary['minutes']} min of interaction)")


if __name__ == "__main__":
    main()
