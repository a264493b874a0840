"""How much of what a grip changes does a checkpoint predict? On the dataset's val episodes,
the latent MSE of the "nothing changes" predictor (z_t+1 = z_t) against the model's one-step
prediction (real history) and its open-loop rollout from the untouched cube (the way CEM uses
it), with latents averaged over k x k patch windows as the planner's cost does
(policy.cem_cost_pool). Ratio 1.0: the model predicts nothing; 0.0: it predicts everything.

    .venv/bin/python benchmarks/prediction_accuracy.py DATASET_ROOT CHECKPOINT [CHECKPOINT ...]
    e.g. outputs/paper/plasticine_grips outputs/paper/train/learned_seed0
"""

import sys
from pathlib import Path

import numpy as np
import torch

from eval.evaluate import resolve_checkpoint
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
from policies.deform_wm.train import split_episodes

POOLS = (1, 2)


def main() -> None:
    root, runs = Path(sys.argv[1]), sys.argv[2:]
    ds = LeRobotDataset("local/prediction_accuracy", root=root, episodes=split_episodes(root, "val"))
    frames: dict[int, list] = {}
    for i in range(len(ds)):
        s = ds[i]
        frames.setdefault(int(s["episode_index"]), []).append((s["observation.images.top"], s["action"]))
    print(f"{len(frames)} val episodes of {root}")
    for run in runs:
        policy = DeformWMPolicy.from_pretrained(resolve_checkpoint(run)).eval()
        sums = {k: np.zeros(3) for k in POOLS}  # copy, one-step, open loop
        for episode in frames.values():
            images = torch.stack([f[0] for f in episode])
            actions = torch.stack([f[1] for f in episode])[:-1]  # the last frame's action is padding
            z = policy.encode(images)
            open_loop = policy.rollout(z[:1], actions[None])[0]
            for t in range(len(actions)):
                one_step = policy.rollout(z[None, : t + 1], actions[None, t : t + 1],
                                          actions[None, :t] if t else None)[0, -1]
                for k in POOLS:
                    sums[k] += [policy.latent_cost(pred, z[t + 1], pool=k).item() for pred in (z[t], one_step, open_loop[t])]
        for k, (copy, one, open_) in sums.items():
            print(f"{Path(run).name:<28} pool {k}: no-change {copy:.3f}  one-step {one:.3f} (ratio {one / copy:.2f})"
                  f"  open-loop {open_:.3f} (ratio {open_ / copy:.2f})")


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
