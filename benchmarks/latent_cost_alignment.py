"""Does a planning cost rank shapes the way Chamfer distance does? With a perfect world model,
CEM can only be as good as its cost. For every goal of a goal set and every grip-boundary state
of an exported dataset (its saved particles and images), this prints the Spearman correlation
between the true Chamfer distance (mean-L2) to the goal and each cost, and the Chamfer distance
of the state each cost ranks first ("retrieval"): the costs are real images through a
checkpoint's encoder, latent patches averaged over k x k windows (policy.cem_cost_pool), and
pixel MSE for reference. "oracle" is the best state by Chamfer distance itself.

    .venv/bin/python benchmarks/latent_cost_alignment.py GOALS_DIR DATASET_ROOT CHECKPOINT [CHECKPOINT ...]
    e.g. outputs/paper/eval/goals outputs/paper/plasticine_grips outputs/paper/train/learned_seed0
"""

import sys
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tqdm import tqdm

from deform_dataset.export import episode_file
from eval.evaluate import resolve_checkpoint
from eval.goals import GoalSet
from eval.metrics import chamfer_both
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

POOLS = (1, 2, 3)


def load_states(root: Path) -> tuple[torch.Tensor, list[np.ndarray]]:
    ds = LeRobotDataset("local/alignment", root=root)
    images, particles, cache = [], [], {}
    for i in tqdm(range(len(ds)), desc="dataset frames"):
        s = ds[i]
        ep, k = int(s["episode_index"]), int(s["frame_index"])
        if ep not in cache:
            cache[ep] = np.load(episode_file(root / "particles", ep))["positions"]
        images.append(s["observation.images.top"])
        particles.append(cache[ep][k])
    return torch.stack(images), particles


def report(name: str, cds: list[np.ndarray], costs: list[np.ndarray]) -> None:
    rho = [spearmanr(cd, c)[0] for cd, c in zip(cds, costs, strict=True)]
    picked = [cd[c.argmin()] for cd, c in zip(cds, costs, strict=True)]
    print(f"{name:<32} rho per goal {np.round(rho, 2)}  mean {np.mean(rho):.2f}   retrieval CD {np.mean(picked):.4f}")


def main() -> None:
    goals_dir, root, runs = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
    goals = GoalSet.load(goals_dir)
    images, particles = load_states(root)
    cds = [np.array([chamfer_both(g.particles, p)["chamfer_l2"] for p in particles]) for g in goals.goals]
    print(f"{len(goals)} goals x {len(particles)} states; oracle retrieval CD {np.mean([cd.min() for cd in cds]):.4f}, "
          f"untouched cube {np.mean([cd[0] for cd in cds]):.4f}")
    goal_images = [torch.from_numpy(g.image_224).permute(2, 0, 1).float() / 255 for g in goals.goals]
    report("pixel MSE", cds, [((images - gi) ** 2).mean((1, 2, 3)).numpy() for gi in goal_images])
    for run in runs:
        policy = DeformWMPolicy.from_pretrained(resolve_checkpoint(run)).eval()
        z = policy.encode(images)
        z_goals = policy.encode(np.stack([g.image_224 for g in goals.goals]))
        for k in POOLS:
            costs = [policy.latent_cost(z, zg, pool=k).numpy() for zg in z_goals]
            report(f"{Path(run).name} pool {k}", cds, costs)


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
