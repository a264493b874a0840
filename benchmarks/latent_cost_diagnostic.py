"""Is the world model or the search the bottleneck? For each goal, the model's own latent cost
(policy.latent_cost, the planner's) of: the untouched cube, the goal's true grips, their
first T, and the plan deform-eval executed. If the true grips do not score clearly better than no-op, CEM
is optimising a landscape that cannot find the goal, whatever the number of samples.

    .venv/bin/python benchmarks/latent_cost_diagnostic.py EVAL_DIR CHECKPOINT_RUN [CHECKPOINT_RUN ...]
    e.g. outputs/paper/eval outputs/paper/train/learned_seed0
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

from deform_dataset.sim import PlasticineSim
from eval.goals import GoalSet
from eval.rollout import GripExecutor
from eval.settings import load_settings
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy


def main() -> None:
    eval_dir, runs = Path(sys.argv[1]), sys.argv[2:]
    goals = GoalSet.load(eval_dir / "goals")
    results = json.loads((eval_dir / "results.json").read_text())
    st = load_settings(goal_set=goals, goals_where=str(eval_dir / "goals"))  # deform-eval's loader
    start = GripExecutor(PlasticineSim(st.sim, st.grip, st.render), st.render.out_size).start().start_image
    print("run, goal: latent cost of  noop | true grips (n) | true first T | executed plan  (CD of the plan)")
    for run in runs:
        policy = DeformWMPolicy.from_pretrained(str(Path(run) / "checkpoints" / "last" / "pretrained_model")).eval()
        method = next(k for k in results["methods"] if k.endswith("@" + Path(run).name) or k == "deform_wm[learned]")
        for goal, row in zip(goals.goals, results["methods"][method]["per_goal"]):
            z_goal = policy.encode(goal.image_224[None])

            def cost(actions) -> float:
                z = policy.rollout(start[None], torch.tensor(np.asarray(actions, np.float32))[None])
                return float(policy.latent_cost(z[:, -1], z_goal).mean())

            noop = float(policy.latent_cost(policy.encode(start[None]), z_goal).mean())
            plan = np.asarray(row["actions"], np.float32)
            print(f"{Path(run).name}, goal {goal.index}: {noop:.3f} | {cost(goal.actions):.3f} ({len(goal.actions)}) | "
                  f"{cost(goal.actions[:len(plan)]):.3f} | {cost(plan):.3f}  (CD {row['chamfer_l2']:.4f})")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
