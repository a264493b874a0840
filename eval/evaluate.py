"""deform-eval: plan grips toward goal shapes with one or several checkpoints, execute them in the
simulator, and compare with baselines on the same goals.

    deform-eval --policy.path=outputs/train/learned,outputs/train/dinov2 --output_dir=outputs/eval

Writes results.json, results.md, results.png and rollouts.rrd into --output_dir, the goal set
into <output_dir>/goals (reuse it with --goals.path), and an "Evaluation" section into each
checkpoint's README.md. Methods: one per checkpoint ("deform_wm[<encoder>]"), then the
baselines noop (the untouched cube), random (grips from the training distribution, mean over
--random.draws draws) and replay (the goal's own grips: about 0, proof of determinism).

Simulator settings come from the checkpoints' dataset (<dataset.root>/meta/deform_sim.json)
when present, else from the goal set, else the defaults; --sim.*, --grip.*, --render.* flags
override them. A flag that contradicts the training dataset, or a goal set made with other
settings, is refused.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np

from deform_dataset.config import GripConfig, RenderConfig, SimConfig
from deform_dataset.distributed import RayArgs, check_executor
from eval import report
from eval.cards import update_model_card
from eval.executors import ray_executor_session, rollout_runner
from eval.goals import GOAL_SEED_BASE, IGNORED_SIM_FIELDS, GoalSet, action_array, config_diff, make_goal_set, plain_dict
from eval.metrics import SHAPE_METRICS
from eval.rollout import config_from_dict, execute_grip, read_dataset_sim_json, start_rollout

log = logging.getLogger("deform-eval")
RANDOM_SEED_BASE = 2_000_000  # random-baseline grips: seed RANDOM_SEED_BASE + 1000 * goal + draw


@dataclass
class GoalsArgs:
    path: str | None = None  # an existing goal set folder; None: make one into <output_dir>/goals
    num: int = 5
    min_grips: int = 4  # training episodes have 3 grips: 4-6 makes them out of distribution
    max_grips: int = 6
    seed_base: int = GOAL_SEED_BASE  # goal k uses seed seed_base + k (held out from training's 0..E-1)


@dataclass
class PolicyArgs:
    path: str | None = None  # checkpoint folder(s), comma-separated, or repeat --policy.path
    device: str = "cpu"


@dataclass
class PlanArgs:
    horizon: int | None = None  # grips per rollout (policies and random); None: the first checkpoint's policy.horizon
    samples: int | None = None  # CEM overrides; None: the checkpoint's values
    iterations: int | None = None
    elites: int | None = None
    cost_pool: int | None = None  # policy.cem_cost_pool override (patch window averaged before the cost)
    seed: int = 0


@dataclass
class RandomArgs:
    draws: int = 3


@dataclass
class EvalConfig:
    output_dir: str = "outputs/eval"
    policy: PolicyArgs = field(default_factory=PolicyArgs)
    goals: GoalsArgs = field(default_factory=GoalsArgs)
    plan: PlanArgs = field(default_factory=PlanArgs)
    random: RandomArgs = field(default_factory=RandomArgs)
    mpc: bool = False
    baselines: bool = True
    sim: SimConfig = field(default_factory=SimConfig)
    grip: GripConfig = field(default_factory=GripConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    rerun_max_points: int = 2000
    update_cards: bool = True
    executor: str = "local"  # "ray": open-loop rollouts and baselines as Ray tasks (same results; MPC stays here)
    ray: RayArgs = field(default_factory=RayArgs)


# ---- checkpoints ------------------------------------------------------------------------------
def resolve_checkpoint(path: str) -> Path:
    """A training output folder, a checkpoints/<step> folder or a pretrained_model folder."""
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    raise FileNotFoundError(
        f"--policy.path={path}: no checkpoint there (expected config.json and model.safetensors in it, "
        f"in {p / 'pretrained_model'}, or in {p / 'checkpoints/last/pretrained_model'})"
    )


def load_policy(ckpt: Path, args: EvalConfig):
    import torch

    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    policy = DeformWMPolicy.from_pretrained(ckpt)
    policy.to(args.policy.device).eval()
    c, p = policy.config, args.plan
    c.cem_samples = p.samples or c.cem_samples
    c.cem_iterations = p.iterations or c.cem_iterations
    c.cem_elites = min(p.elites or c.cem_elites, c.cem_samples)
    c.cem_cost_pool = p.cost_pool or c.cem_cost_pool
    if not 1 <= c.cem_cost_pool <= c.patches_per_side:
        raise ValueError(f"--plan.cost_pool={c.cem_cost_pool}: expected 1..{c.patches_per_side} "
                         f"(patches per side of {ckpt})")
    c.seed = p.seed
    torch.manual_seed(p.seed)
    return policy


def policy_image_size(policy, ckpt: Path) -> int:
    feat = policy.config.input_features.get(policy.config.image_key)
    if feat is None:
        raise ValueError(f"{ckpt / 'config.json'}: input_features has no {policy.config.image_key!r}")
    return int(feat.shape[-1])


def dataset_sim_of(ckpt: Path) -> dict | None:
    """meta/deform_sim.json of the dataset the checkpoint was trained on, if it can be found."""
    tc = ckpt / "train_config.json"
    if not tc.is_file():
        return None
    root = (json.loads(tc.read_text()).get("dataset") or {}).get("root")
    found = read_dataset_sim_json(root) if root else None
    if root and found is None:
        log.warning("%s: dataset.root=%s has no meta/deform_sim.json (moved, or a relative path from another "
                    "folder?): simulator settings fall back to the goal set or the defaults", tc, root)
    return found


def method_names(ckpts: list[Path], policies) -> list[str]:
    names = [f"deform_wm[{p.config.encoder}]" for p in policies]
    if len(set(names)) < len(names):  # two checkpoints with the same encoder: add the run folder
        names = [f"{n}@{_run_name(c)}" for n, c in zip(names, ckpts, strict=True)]
    return names


def _run_name(ckpt: Path) -> str:
    parts = ckpt.resolve().parts
    return parts[-4] if len(parts) >= 4 and parts[-3] == "checkpoints" else ckpt.resolve().parent.name


# ---- simulator settings -----------------------------------------------------------------------
def explicit_flags(argv: list[str]) -> set[str]:
    """Dotted keys given on the command line (e.g. 'sim.n_particles')."""
    keys = set()
    for a in argv:
        if a.startswith("--") and "=" in a:
            keys.add(a[2:].split("=", 1)[0])
    return keys


def resolve_sim_settings(args: EvalConfig, flags: set[str], dataset_sims: list[dict], goal_set: GoalSet | None):
    """Base = the training dataset's settings (else the goal set's, else defaults); flags override."""
    base: dict[str, dict] = {}
    source = "defaults"
    if dataset_sims:
        ref = dataset_sims[0]
        for other in dataset_sims[1:]:
            for part in ("sim", "grip", "render"):
                probs = config_diff(part, ref.get(part, {}), other.get(part, {}), IGNORED_SIM_FIELDS)
                if probs:
                    raise ValueError(f"the checkpoints were trained on datasets with different simulators "
                                     f"({ref['_path']} vs {other['_path']}): " + "; ".join(probs))
        base, source = {k: v for k, v in ref.items() if k != "_path"}, ref["_path"]
    elif goal_set is not None:
        base, source = {"sim": goal_set.sim, "grip": goal_set.grip, "render": goal_set.render}, "goal set"
    out = {}
    for part, cls in (("sim", SimConfig), ("grip", GripConfig), ("render", RenderConfig)):
        cfg = config_from_dict(cls, base[part], f"{source}: {part}") if part in base else cls()
        given = getattr(args, part)
        for key in sorted(k for k in flags if k.startswith(part + ".")):
            name = key.split(".")[1]
            if not hasattr(cfg, name):
                continue
            value = copy.deepcopy(getattr(given, name))
            if dataset_sims and part in base and name in base[part] and name not in IGNORED_SIM_FIELDS:
                stored = base[part][name]
                if plain_dict({"v": value})["v"] != stored:
                    raise ValueError(
                        f"--{key}={value!r} contradicts the training dataset ({source}: {part}.{name}={stored!r}); "
                        f"the policy was trained on that simulator. Drop the flag to evaluate in it.")
            setattr(cfg, name, value)
        out[part] = cfg
    out["sim"].validate()
    return out["sim"], out["grip"], out["render"], source


# ---- rollouts ---------------------------------------------------------------------------------
def run_actions(sim, goal, actions, out_size, label):
    ro = start_rollout(sim, goal, out_size)
    for j, a in enumerate(actions):
        ro.grips.append(execute_grip(sim, a, goal, out_size, where=f"{label}, goal {goal.index}, grip {j + 1}"))
    return ro


def random_actions(rng, grip_cfg, n: int) -> np.ndarray:
    from deform_dataset.episodes import sample_grip

    return np.stack([action_array(sample_grip(rng, grip_cfg)) for _ in range(n)])


def per_goal_entry(goal, ro, plan_time=None, latent_cost=None, extra=None) -> dict:
    m = ro.final_metrics
    entry = {"goal": goal.index, "seed": goal.seed, "chamfer_sq": m["chamfer_sq"], "chamfer_l2": m["chamfer_l2"],
             "image_mse": m["image_mse"], "plan_time_s": plan_time, "final_latent_cost": latent_cost,
             "actions": [g.action.tolist() for g in ro.grips],
             "chamfer_l2_per_grip": [ro.start_metrics["chamfer_l2"]] + [g.metrics["chamfer_l2"] for g in ro.grips]}
    # The final image rides along for the figure; popped before results.json is written.
    return entry | (extra or {}) | {"_final_image": ro.final_image}


def log_rollout(recorder, method, goal, ro, plans=()) -> None:
    root = recorder.begin_rollout(method, goal.index, goal.image_224, goal.particles, ro.start_image,
                                  ro.start_particles, ro.start_metrics)
    for grip_index, costs in plans:
        recorder.log_plan(root, grip_index, costs)
    for j, g in enumerate(ro.grips):
        recorder.log_grip(root, j + 1, g.image, g.particles, g.fingers, g.action, g.metrics)
    recorder.end_rollout()


def evaluate_policy(policy, name, goal_set, sim, grip_cfg, out_size, args, horizon, recorder, bar, rollouts):
    """Open loop: one batched CEM plan for all goals, then execute. MPC: per goal, replan after
    every grip over the remaining grips (the horizon shrinks, so every method makes `horizon` grips)."""
    goals = goal_set.goals
    start = start_rollout(sim, goals[0], out_size).start_image
    per_goal = []
    if not args.mpc:
        acts, info = policy.plan(np.stack([start] * len(goals)), np.stack([g.image_224 for g in goals]), horizon)
        share = info["plan_time_s"] / len(goals)  # one batched plan: each goal's share of its time
        done = rollouts([(g, acts[k], name) for k, g in enumerate(goals)])
        for k, (g, ro) in enumerate(zip(goals, done, strict=True)):
            per_goal.append(per_goal_entry(g, ro, share, float(info["final_cost"][k])))
            log_rollout(recorder, name, g, ro, [(1, info["cem_costs"][k])])
            bar.update(1)
        return per_goal
    for g in goals:
        policy.reset()
        ro = start_rollout(sim, g, out_size)
        plans, t_plan, cost = [], 0.0, None
        for j in range(horizon):
            acts, info = policy.plan(ro.final_image[None], g.image_224[None], horizon - j)
            t_plan += info["plan_time_s"]
            cost = float(info["final_cost"][0])
            plans.append((j + 1, info["cem_costs"][0]))
            a = acts[0, 0]
            ro.grips.append(execute_grip(sim, a, g, out_size, where=f"{name}, goal {g.index}, grip {j + 1}"))
        per_goal.append(per_goal_entry(g, ro, t_plan, cost))
        log_rollout(recorder, name, g, ro, plans)
        bar.update(1)
    return per_goal


def evaluate_baselines(goal_set, sim, grip_cfg, out_size, args, horizon, recorder, bar, rollouts) -> dict:
    out = {"noop": [], "random": [], "replay": []}
    jobs = []
    for g in goal_set.goals:
        jobs.append((g, [], "noop"))
        for d in range(args.random.draws):
            rng = np.random.default_rng(RANDOM_SEED_BASE + 1000 * g.seed + d)
            jobs.append((g, random_actions(rng, grip_cfg, horizon), f"random draw {d}"))
        jobs.append((g, g.actions, "replay"))
    done = rollouts(jobs)
    for g in goal_set.goals:
        ro = next(done)
        out["noop"].append(per_goal_entry(g, ro))
        log_rollout(recorder, "noop", g, ro)
        bar.update(1)
        draws = []
        for d in range(args.random.draws):
            ro = next(done)
            draws.append(per_goal_entry(g, ro))
            if d == 0:
                log_rollout(recorder, "random", g, ro)  # the recording shows draw 0; results average all
        mean = {k: float(np.mean([e[k] for e in draws])) for k in SHAPE_METRICS}
        out["random"].append(draws[0] | mean | {"draws": [{k: e[k] for k in mean} | {"actions": e["actions"]}
                                                          for e in draws]})  # figure: draw 0's image
        bar.update(1)
        ro = next(done)
        out["replay"].append(per_goal_entry(g, ro))
        log_rollout(recorder, "replay", g, ro)
        bar.update(1)
    return out


# ---- main -------------------------------------------------------------------------------------
def split_policy_paths(args: EvalConfig) -> list[str]:
    if not args.policy.path:
        return []
    return [p for p in str(args.policy.path).strip("[]").split(",") if p.strip()]


def run(args: EvalConfig, flags: set[str] | None = None) -> dict:
    from tqdm import tqdm

    from deform_dataset.sim import PlasticineSim
    from eval.rerun_log import RolloutRecorder

    flags = flags or set()
    t_start = time.perf_counter()
    out_dir = Path(args.output_dir)
    ckpts = [resolve_checkpoint(p) for p in split_policy_paths(args)]
    if not ckpts and not args.baselines:
        raise ValueError("nothing to evaluate: give --policy.path or leave --baselines=true")
    check_executor(args.executor, args.ray)
    goal_set = GoalSet.load(args.goals.path) if args.goals.path else None
    dataset_sims = [d for d in (dataset_sim_of(c) for c in ckpts) if d is not None]
    sim_cfg, grip_cfg, render_cfg, source = resolve_sim_settings(args, flags, dataset_sims, goal_set)
    log.info("simulator settings from %s", source)
    policies = [load_policy(c, args) for c in ckpts]
    for c, p in zip(ckpts, policies, strict=True):
        size = policy_image_size(p, c)
        if size != render_cfg.out_size:
            raise ValueError(f"{c}: the policy was trained on {size}px images ({p.config.image_key}), but the "
                             f"evaluation renders {render_cfg.out_size}px (render.out_size): they must match")
    names = method_names(ckpts, policies)
    horizon = args.plan.horizon or (policies[0].config.horizon if policies else 3)

    if goal_set is not None:  # every refusal before the simulator is built: errors come fast
        goals_path = Path(args.goals.path)
        goal_set.check_compatible(sim_cfg, grip_cfg, render_cfg, str(goals_path))
        for key in ("num", "min_grips", "max_grips", "seed_base"):
            stored = len(goal_set) if key == "num" else getattr(goal_set, key)
            if f"goals.{key}" in flags and getattr(args.goals, key) != stored:
                raise ValueError(f"--goals.{key}={getattr(args.goals, key)} but the goal set {goals_path} has "
                                 f"{key}={stored}: drop the flag, or omit --goals.path to make a new set")
    goals_dir = out_dir / "goals"
    if goal_set is None and goals_dir.exists():
        raise FileExistsError(f"{goals_dir} exists: pass --goals.path={goals_dir} to reuse it, or another --output_dir")

    sim = PlasticineSim(sim_cfg, grip_cfg, render_cfg)
    if goal_set is None:
        with tqdm(total=args.goals.num, desc="making goals", unit="goal") as goal_bar:
            goal_set = make_goal_set(sim, sim_cfg, grip_cfg, render_cfg, args.goals.num, args.goals.min_grips,
                                     args.goals.max_grips, args.goals.seed_base, progress=lambda k: goal_bar.update(1))
        goals_path = goal_set.save(goals_dir)

    all_methods = names + (["noop", "random", "replay"] if args.baselines else [])
    out_dir.mkdir(parents=True, exist_ok=True)
    rrd_path = out_dir / "rollouts.rrd"
    # Written as rollouts.partial.rrd (flushed after every rollout, so a crash keeps what finished)
    # and renamed when complete: a rollouts.rrd is always a whole recording.
    recorder = RolloutRecorder(out_dir / "rollouts.partial.rrd", all_methods, len(goal_set), sim_cfg.n_particles,
                               max_points=args.rerun_max_points,
                               recording_id=f"deform_wm_eval-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
    per_method: dict[str, list] = {}
    kinds: dict[str, dict] = {}
    bar = tqdm(total=len(goal_set) * len(all_methods), desc="goals x methods", unit="rollout")
    rollouts = rollout_runner(args.executor, args.ray, run_actions, sim, (sim_cfg, grip_cfg, render_cfg),
                              render_cfg.out_size)
    leave_ray = ray_executor_session(args.executor, args.ray)
    try:
        for name, ckpt, policy in zip(names, ckpts, policies, strict=True):
            bar.set_postfix_str(name)
            per_method[name] = evaluate_policy(policy, name, goal_set, sim, grip_cfg, render_cfg.out_size,
                                               args, horizon, recorder, bar, rollouts)
            c = policy.config
            kinds[name] = {"kind": "policy", "checkpoint": str(ckpt), "encoder": c.encoder,
                           "cem": {"samples": c.cem_samples, "iterations": c.cem_iterations,
                                   "elites": c.cem_elites, "cost_pool": c.cem_cost_pool,
                                   "horizon": horizon}}
        if args.baselines:
            bar.set_postfix_str("baselines")
            per_method |= evaluate_baselines(goal_set, sim, grip_cfg, render_cfg.out_size, args, horizon,
                                             recorder, bar, rollouts)
            kinds |= {"noop": {"kind": "noop"}, "random": {"kind": "random", "draws": args.random.draws},
                      "replay": {"kind": "replay"}}
    finally:
        leave_ray()
        bar.close()
        recorder.close()
    os.replace(recorder.path, rrd_path)
    finals = {name: [e.pop("_final_image") for e in per_method[name]] for name in all_methods}

    results = {
        "config": {"policy_paths": [str(c) for c in ckpts], "mpc": args.mpc, "horizon": horizon,
                   "random_draws": args.random.draws, "image_size": render_cfg.out_size,
                   "plan_seed": args.plan.seed, "settings_source": source,
                   "sim": plain_dict(sim_cfg), "grip": plain_dict(grip_cfg), "render": plain_dict(render_cfg)},
        "goal_set": {"path": str(goals_path), "seeds": [g.seed for g in goal_set.goals],
                     "num_grips": [len(g.actions) for g in goal_set.goals], "min_grips": goal_set.min_grips,
                     "max_grips": goal_set.max_grips, "n_particles": goal_set.n_particles},
        "methods": {},
        "wall_time_s": None,
    }
    for name in all_methods:
        mean, std = report.summarize(per_method[name])
        results["methods"][name] = kinds[name] | {"mean": mean, "std": std, "per_goal": per_method[name]}
    results["wall_time_s"] = time.perf_counter() - t_start
    report.write_results_json(out_dir / "results.json", results)
    report.write_results_md(out_dir / "results.md", results)
    report.make_figure(out_dir / "results.png", [g.image_224 for g in goal_set.goals], finals, results)
    if args.update_cards:
        table = report.results_table(results)
        for ckpt in ckpts:
            update_model_card(ckpt, f"Goal reaching on {len(goal_set)} out-of-distribution goals "
                                    f"({goal_set.min_grips}-{goal_set.max_grips} grips; seeds {results['goal_set']['seeds']}), "
                                    f"{'MPC' if args.mpc else 'open loop'}, written by deform-eval:\n\n{table}\n")
    return results


def parse_args(argv: list[str]) -> tuple[EvalConfig, set[str]]:
    # Several --policy.path flags -> one comma-separated value (draccus keeps only the last).
    paths = [a.split("=", 1)[1] for a in argv if a.startswith("--policy.path=")]
    argv = [a for a in argv if not a.startswith("--policy.path=")] + ([f"--policy.path={','.join(paths)}"] if paths else [])
    return draccus.parse(EvalConfig, args=argv), explicit_flags(argv)


def run_cli(argv: list[str]) -> dict:
    """deform-eval with these arguments; returns the results (what results.json holds)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args, flags = parse_args(list(argv))
    results = run(args, flags)
    print(report.results_table(results))
    print(f"wrote {Path(args.output_dir).resolve()}/results.{{json,md,png}} and rollouts.rrd "
          f"({results['wall_time_s']:.0f} s); open the recording with: rerun {Path(args.output_dir) / 'rollouts.rrd'}")
    return results


def main() -> None:
    run_cli(sys.argv[1:])


if __name__ == "__main__":
    main()
