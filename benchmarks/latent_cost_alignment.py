"""Does a planning cost rank shapes the way Chamfer distance does? With a perfect world model,
CEM can only be as good as its cost. Every recorded state of a dataset's episodes (the cube and
the shape after each grip, from its particles/) is rendered by the export's camera, and for each
goal every cost ranks them: the true Chamfer distance of the particles (the reference), the pixel
MSE of the RGB images the models see, the MSE of the height maps the renderer shades them from,
the silhouette mismatch, and for each checkpoint its latent cost on k x k patch windows
(policy.cem_cost_pool = k; --levels: pyramids of them, policy.cem_cost_levels) in both cost
spaces: the encoder's latents and their image under the patch decoder
(policy.cem_cost_space=decoded). A cost that identifies shapes picks a state
(top-1) whose true distance is near the best one's, and ranks all states like the Chamfer
distance (Spearman rho). It separates "the image does not show the shape" from "the model
predicts the image wrongly" without any planning, in a few minutes:

    python benchmarks/latent_cost_alignment.py outputs/q/data60 outputs/q/goals_in_horizon outputs/q/goals_ood \
        --checkpoint outputs/q/train/px196_s0 --checkpoint outputs/q/train/first_s0

With `--fit_metric STEPS` each checkpoint also gets a fitted metric: a small per-window MLP over its
2 x 2-pooled patch latents, trained STEPS steps so that the RMS distance of two states' embeddings
regresses their true Chamfer distance (random pairs of the ranked states, 512 particles each). It
asks whether a cost learned for Chamfer ranks shapes better than the latent MSE the planner uses.

Prints, per goal folder, the mean over goals of: the top-1 state's Chamfer distance / no-op, the
mean of the top-5's / no-op, and rho, per cost; writes the same per goal as JSON with --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from scipy.stats import spearmanr
from tqdm import tqdm

from deform_dataset.export import episode_file
from deform_dataset.render import downsample
from deform_dataset.sim import PlasticineSim
from eval.evaluate import resolve_checkpoint
from eval.goals import GoalSet
from eval.metrics import chamfer_both
from eval.settings import load_settings
from policies.deform_wm.action_prior import split_episodes
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy


def training_states(root: Path, split: str) -> np.ndarray:
    """(M, N, 3) every recorded grip state of the split's episodes (world frame)."""
    info = json.loads((root / "meta" / "info.json").read_text())
    episodes = range(info["total_episodes"]) if split == "all" else split_episodes(root, split)
    files = [episode_file(root / "particles", e) for e in episodes]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"{root}: no particles for {len(missing)} episode(s), e.g. {missing[0]} "
                                "(export with particles to run this benchmark)")
    return np.concatenate([np.load(f)["positions"] for f in files])


def views(sim: PlasticineSim, particles: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The export camera's (size, size, 3) uint8 image and (size, size) height map (m) of a state."""
    sim.set_particles(particles)
    rgb = downsample(sim.render(), size)
    return rgb, downsample(sim.renderer.smooth.to_numpy(), size)


class FittedMetric(nn.Module):
    """Patch latents (M, N, D) -> embeddings (M, E'): 2 x 2 windows averaged, then a per-window MLP."""

    def __init__(self, dim: int, hidden: int = 128, out: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, out))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        side = int(round(z.shape[-2] ** 0.5))
        grid = z.float().reshape(-1, side, side, z.shape[-1]).permute(0, 3, 1, 2)
        return self.net(F.avg_pool2d(grid, 2, ceil_mode=True).flatten(2).transpose(1, 2)).flatten(1)


def fit_metric(z: torch.Tensor, states: np.ndarray, steps: int, pairs: int = 200_000, points: int = 512,
               seed: int = 0) -> FittedMetric:
    """A FittedMetric whose embedding distance regresses the states' Chamfer distance (mean-L2)."""
    g = torch.Generator().manual_seed(seed)
    keep = torch.randperm(states.shape[1], generator=g)[:points]
    sub = torch.as_tensor(states[:, keep.numpy()], dtype=torch.float32)
    i, j = torch.randint(len(sub), (2, pairs), generator=g)

    def chamfer_l2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # batched eval.metrics.chamfer_both, float32
        d = torch.cdist(a, b)
        return d.min(2).values.mean(1) + d.min(1).values.mean(1)

    cd = torch.cat([chamfer_l2(sub[i[k:k + 1000]], sub[j[k:k + 1000]])
                    for k in tqdm(range(0, pairs, 1000), desc="pair distances", unit="k")])
    scale = cd.mean()
    metric = FittedMetric(z.shape[-1])
    opt = torch.optim.AdamW(metric.parameters(), 1e-3, weight_decay=1e-4)
    for _ in tqdm(range(steps), desc="fit metric", unit="step"):
        q = torch.randint(pairs, (4096,), generator=g)
        e = metric(z)  # every state once per step: the MLP runs per state, not per pair
        pred = ((e[i[q]] - e[j[q]]).pow(2).mean(-1) + 1e-8).sqrt()
        loss = (pred - cd[q] / scale).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return metric.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="a deform-export dataset with particles/")
    ap.add_argument("goals", nargs="+", type=Path)
    ap.add_argument("--split", default="train", help="the dataset split whose states are ranked, or 'all'")
    ap.add_argument("--pools", type=int, nargs="+", default=[1, 2], help="patch windows of the latent costs")
    ap.add_argument("--levels", type=int, nargs="+", default=[1],
                    help="pyramid levels of each latent cost (policy.cem_cost_levels); levels that do not fit "
                         "a checkpoint's patch grid are left out")
    ap.add_argument("--checkpoint", action="append", default=[], help="a world model whose latent cost to rank by")
    ap.add_argument("--fit_metric", type=int, default=0, metavar="STEPS",
                    help="also rank by a metric fitted to the Chamfer distances of the states' pairs (see above)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    states = training_states(a.dataset, a.split)
    first = GoalSet.load(a.goals[0])
    st = load_settings(goal_set=first, goals_where=a.goals[0], overrides={"sim": {"num_threads": a.threads}})
    size = st.render.out_size
    sim = PlasticineSim(st.sim, st.grip, st.render)
    cube = sim.particles()
    cand = [views(sim, p, size) for p in tqdm(states, desc="render states", unit="state")]
    rgb = np.stack([c[0] for c in cand]).astype(np.float32) / 255
    height = np.stack([c[1] for c in cand])
    policies = {}
    for path in a.checkpoint:
        p = DeformWMPolicy.from_pretrained(str(resolve_checkpoint(path))).eval()
        z = torch.cat([p.encode(np.stack([c[0] for c in cand[k:k + 64]])) for k in range(0, len(cand), 64)])
        z = z.float().detach()
        metric = fit_metric(z, states, a.fit_metric) if a.fit_metric else None
        with torch.no_grad():  # the states' embeddings once, not once per goal
            embedded = metric(z) if metric is not None else None
        policies[Path(path).name] = (p, z, metric, embedded)
    results = {"dataset": str(a.dataset), "states": len(states), "suites": {}}
    for folder in a.goals:
        gs = first if folder == a.goals[0] else GoalSet.load(folder)
        gs.check_compatible(st.sim, st.grip, st.render, str(folder))
        rows = []
        for g in tqdm(gs.goals, desc=f"goals {folder.name}", unit="goal"):
            g_rgb, g_height = views(sim, g.particles, size)
            cd = np.array([chamfer_both(s, g.particles)["chamfer_l2"] for s in states])
            noop = chamfer_both(cube, g.particles)["chamfer_l2"]
            costs = {"chamfer_l2": cd,
                     "rgb_mse": ((rgb - g_rgb.astype(np.float32) / 255) ** 2).mean(axis=(1, 2, 3)),
                     "height_mse": ((height - g_height) ** 2).mean(axis=(1, 2)),
                     "silhouette": ((height > 0) != (g_height > 0)).mean(axis=(1, 2))}
            for name, (p, z, metric, embedded) in policies.items():
                z_goal = p.encode(g_rgb[None])
                if metric is not None:
                    with torch.no_grad():
                        costs[f"{name} fitted metric"] = (embedded - metric(z_goal)).pow(2).mean(-1).numpy()
                for space in ("latent", "decoded") if p.patch_decoder is not None else ("latent",):
                    for k in a.pools:
                        for n in (n for n in a.levels if k * 2 ** (n - 1) <= p.config.patches_per_side):
                            label = f"{name} {space} pool {k}" + (f" levels {n}" if n > 1 else "")
                            costs[label] = p.latent_cost(z, z_goal, pool=k, space=space, levels=n).numpy()
            row = {}
            for name, c in costs.items():
                order = np.argsort(c, kind="stable")
                row[name] = {"top1": float(cd[order[0]] / noop), "top5": float(cd[order[:5]].mean() / noop),
                             "rho": float(spearmanr(c, cd).statistic)}
            rows.append(row)
        summary = {name: {k: float(np.mean([r[name][k] for r in rows])) for k in ("top1", "top5", "rho")}
                   for name in rows[0]}
        results["suites"][str(folder)] = {"goals": len(rows), "mean": summary, "per_goal": rows}
        print(f"\n{folder}: {len(rows)} goals, {len(states)} states of {a.dataset} ({a.split})")
        print("| cost | top-1 CD / noop | top-5 CD / noop | Spearman rho with CD |\n|---|---|---|---|")
        for name, s in summary.items():
            print(f"| {name} | {s['top1']:.3f} | {s['top5']:.3f} | {s['rho']:.3f} |")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
