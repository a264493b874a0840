"""How much of what a grip changes does a checkpoint predict? On the dataset's val episodes (or train's),
the latent MSE of the "nothing changes" predictor (z_t+1 = z_t) against the model's one-step
prediction (real history) and its open-loop rollout from the untouched cube (the way CEM uses
it), with latents averaged over k x k patch windows as the planner's cost does
(policy.cem_cost_pool). Ratio 1.0: the model predicts nothing; 0.0: it predicts everything.

    .venv/bin/python benchmarks/prediction_accuracy.py DATASET_ROOT CHECKPOINT [CHECKPOINT ...] [--per_grip] [--plot PNG]
        [--split train]
    e.g. outputs/paper/plasticine_grips outputs/paper/train/learned_seed0
    [--episodes 60:85]  any episodes instead of a split (e.g. deform-collect's, the planner's own grips)

--per_grip also prints the ratios of each grip of the episodes (grip t: the transition from the
shape after t - 1 grips), and --plot draws them per checkpoint: on episodes with more grips than
the training data's (deform-export --grips=6), how the model does on shapes it never saw grip;
with the mean costs per episode too, since a ratio alone hides whether the error or the change moved.
--split train measures the episodes the model was trained on: an error as high there as on val says
the model has not fit even the grips it saw; one far lower there, a generalisation gap (session 49: a faster
schedule fit the train grips a little more and the val ones no better).
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from deform_dataset.append import parse_ranges
from eval.evaluate import resolve_checkpoint
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
from policies.deform_wm.train import split_episodes

POOLS = (1, 2)
KINDS = ("no-change", "one-step", "open-loop")


def episode_frames(root: Path, split: str = "val", episodes: str | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(images (F, 3, h, w), actions (F - 1, 4)) per episode of the split, or of the EPISODES ranges ("60:85,90:95")
    instead; the last frame's action is padding."""
    if episodes is None:
        chosen = split_episodes(root, split)
    else:
        total = json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
        try:
            chosen = parse_ranges(episodes)
        except ValueError:
            raise ValueError(f"--episodes={episodes!r}: expected ranges like 60:85 or 0:10,60:85") from None
        if not chosen or min(chosen) < 0 or max(chosen) >= total:
            raise ValueError(f"--episodes={episodes}: {root} has episodes 0..{total - 1}")
    ds = LeRobotDataset("local/prediction_accuracy", root=root, episodes=chosen)
    frames: dict[int, list] = {}
    for i in range(len(ds)):
        s = ds[i]
        frames.setdefault(int(s["episode_index"]), []).append((s["observation.images.top"], s["action"]))
    return [(torch.stack([f[0] for f in ep]), torch.stack([f[1] for f in ep])[:-1]) for ep in frames.values()]


@torch.no_grad()
def grip_costs(policy: DeformWMPolicy, episodes) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """({pool: (grips, 3) latent costs of KINDS summed over the episodes at each grip index}, (grips,) episodes per grip)."""
    grips = max(len(a) for _, a in episodes)
    sums = {k: np.zeros((grips, len(KINDS))) for k in POOLS}
    counts = np.zeros(grips)
    for images, actions in episodes:
        z = policy.encode(images)
        open_loop = policy.rollout(z[:1], actions[None])[0]
        for t in range(len(actions)):
            one_step = policy.rollout(z[None, : t + 1], actions[None, t : t + 1],
                                      actions[None, :t] if t else None)[0, -1]
            counts[t] += 1
            for k in POOLS:
                sums[k][t] += [policy.latent_cost(pred, z[t + 1], pool=k).item() for pred in (z[t], one_step, open_loop[t])]
    return sums, counts


def plot(path: Path, ratios: dict[str, np.ndarray], root: Path, split: str = "val") -> None:
    """One line per checkpoint and kind: ratio to no-change against the grip index (pool 2, the planner's)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    for i, (name, r) in enumerate(ratios.items()):
        grips = np.arange(1, len(r) + 1)
        ax.plot(grips, r[:, 0], "-o", color=f"C{i}", label=f"{name} one-step")
        ax.plot(grips, r[:, 1], "--s", color=f"C{i}", label=f"{name} open-loop")
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set(xlabel=f"grip of the episode ({split})", ylabel="latent MSE / no-change (pool 2)",
           title=f"prediction error per grip: {root.name} {split}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path, help="a deform-export dataset with a val split")
    ap.add_argument("runs", nargs="+", help="training runs or pretrained_model folders")
    ap.add_argument("--per_grip", action="store_true", help="also the ratios of each grip index")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the per-grip ratios (pool 2)")
    ap.add_argument("--split", choices=("val", "train"), default="val",
                    help="the episodes measured: train's against val's tells underfitting from a generalisation gap")
    ap.add_argument("--episodes", default=None, metavar="RANGES",
                    help="measure these episodes instead of a split, e.g. 60:85: deform-collect's on-policy episodes "
                         "(the planner's own grips) against as many random ones, both unseen by the checkpoint")
    args = ap.parse_args()
    episodes = episode_frames(args.root, args.split, args.episodes)
    which = f"episodes {args.episodes}" if args.episodes else f"{args.split} episodes"
    print(f"{len(episodes)} {which} of {args.root}")
    ratios = {}
    for run in args.runs:
        policy = DeformWMPolicy.from_pretrained(resolve_checkpoint(run)).eval()
        sums, counts = grip_costs(policy, episodes)
        name = Path(run).name
        for k, s in sums.items():
            copy, one, open_ = s.sum(0)
            print(f"{name:<28} pool {k}: no-change {copy:.3f}  one-step {one:.3f} (ratio {one / copy:.2f})"
                  f"  open-loop {open_:.3f} (ratio {open_ / copy:.2f})")
        r = sums[2][:, 1:] / sums[2][:, :1]
        ratios[name] = r
        if args.per_grip or args.plot:
            print(f"{name:<28} pool 2 per grip (episodes): " + "; ".join(
                f"{t + 1} ({int(counts[t])}): one-step {a:.2f}, open-loop {b:.2f}" for t, (a, b) in enumerate(r)))
            mean = sums[2] / counts[:, None]
            print(f"{name:<28} pool 2 per grip, mean cost per episode: " + "; ".join(
                f"{t + 1}: no-change {c:.4f}, one-step {a:.4f}, open-loop {b:.4f}" for t, (c, a, b) in enumerate(mean)))
    if args.plot:
        plot(args.plot, ratios, args.root, f"episodes {args.episodes}" if args.episodes else args.split)


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
