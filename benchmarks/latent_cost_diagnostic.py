"""Is the world model or the search the bottleneck? For each goal, the model's own latent cost
(policy.latent_cost, the planner's) of: the untouched cube, the goal's true grips, their
first T, and the plan deform-eval executed. If the true grips do not score clearly better than no-op, CEM
is optimising a landscape that cannot find the goal, whatever the number of samples; if the executed
plan scores lower than the true grips while landing farther away, CEM has already searched past the
truth in the model's eyes, and a larger search can only exploit the model's error further.

    .venv/bin/python benchmarks/latent_cost_diagnostic.py EVAL_DIR CHECKPOINT_RUN[=NAME] [...] [--goals DIR]
    e.g. outputs/paper/eval outputs/paper/train/learned_seed0

A run is matched to its method in results.json by its folder's name, or by NAME (e.g. a checkpoint
with an uncertainty head fitted to the run whose plans were evaluated: d4unc_s0=d4ref_s0). When the
checkpoint has an uncertainty head, each cost is followed by its predicted variance (policy.variance_cost
summed over the steps; cost + variance is the planner's cost at --plan.uncertainty_weight=1).

EVAL_DIR holds deform-eval's results.json; the goals are EVAL_DIR/goals unless --goals names them (a
run with --goals.path keeps no copy). Per run, the summary line gives the means over goals of true / noop
and plan / noop, and on how many goals the plan scores below the true grips.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from deform_dataset.sim import PlasticineSim
from eval.evaluate import resolve_checkpoint
from eval.goals import GoalSet
from eval.rollout import GripExecutor
from eval.settings import load_settings
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy


def method_for_run(methods, name: str) -> str:
    """The results.json method that evaluated run NAME: "<method>@NAME" when one evaluation planned with several
    runs, else its one world-model method, "deform_wm[...]" with any --plan.label after it."""
    matches = ([k for k in methods if k.endswith("@" + name)]
               or [k for k in methods if k.startswith("deform_wm[") and "@" not in k])
    if len(matches) != 1:
        raise ValueError(f"{len(matches)} methods for run {name} ({matches or list(methods)}): expected exactly one")
    return matches[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("runs", nargs="+", help="training output dirs (their finished checkpoint, read as deform-eval's "
                    "--policy.path), optionally =NAME of the run whose method in results.json to read")
    ap.add_argument("--goals", type=Path, default=None, help="goal set folder (default: EVAL_DIR/goals)")
    args = ap.parse_args()
    goals_dir = args.goals or args.eval_dir / "goals"
    goals = GoalSet.load(goals_dir)
    results = json.loads((args.eval_dir / "results.json").read_text())
    st = load_settings(goal_set=goals, goals_where=str(goals_dir))  # deform-eval's loader
    start = GripExecutor(PlasticineSim(st.sim, st.grip, st.render), st.render.out_size).start().start_image
    print("run, goal: latent cost of  noop | true grips (n) | true first T | executed plan  (CD of the plan)")
    for spec in args.runs:
        run, _, name = spec.partition("=")
        name = name or Path(run).name
        policy = DeformWMPolicy.from_pretrained(str(resolve_checkpoint(run))).eval()
        uncertain = policy.config.uncertainty_head
        try:
            method = method_for_run(results["methods"], name)
        except ValueError as err:
            raise SystemExit(f"{args.eval_dir / 'results.json'}: {err}") from None
        z_start = policy.encode(start[None])  # the same start for every goal: encoded once per run
        rows = []
        for goal, row in zip(goals.goals, results["methods"][method]["per_goal"]):
            z_goal = policy.encode(goal.image_224[None])

            def cost(actions) -> tuple[float, float]:
                a = torch.tensor(np.asarray(actions, np.float32))[None]
                z, logvar = policy.rollout(z_start, a, with_logvar=True) if uncertain else (policy.rollout(z_start, a), None)
                var = float(policy.variance_cost(logvar).sum()) if uncertain else 0.0
                return float(policy.latent_cost(z[:, -1], z_goal).mean()), var

            def show(c: tuple[float, float]) -> str:
                return f"{c[0]:.3f} + {c[1]:.3f}" if uncertain else f"{c[0]:.3f}"

            plan = np.asarray(row["actions"], np.float32)
            noop, true, planned = float(policy.latent_cost(z_start, z_goal).mean()), cost(goal.actions), cost(plan)
            first_t = true if len(goal.actions) == len(plan) else cost(goal.actions[:len(plan)])
            rows.append((noop, *true, *planned))
            print(f"{name}, goal {goal.index}: {noop:.3f} | {show(true)} ({len(goal.actions)}) | "
                  f"{show(first_t)} | {show(planned)}  (CD {row['chamfer_l2']:.4f})")
        noop, true, true_var, plan, plan_var = np.array(rows).T
        print(f"{name}: true / noop {np.mean(true / noop):.3f}, plan / noop {np.mean(plan / noop):.3f}, "
              f"plan below the true grips on {int((plan < true).sum())}/{len(rows)} goals"
              + (f"; predicted variance / noop: true {np.mean(true_var / noop):.3f}, plan {np.mean(plan_var / noop):.3f}, "
                 f"plan's above the true grips' on {int((plan_var > true_var).sum())}/{len(rows)}; with it the plan "
                 f"scores below on {int((plan + plan_var < true + true_var).sum())}/{len(rows)}" if uncertain else ""))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
