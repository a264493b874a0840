"""results.json, results.md (the paper's Table 1 plus baselines) and the goal-vs-achieved figure."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from eval.cards import atomic_write_text
from eval.metrics import SHAPE_METRICS

METRICS = (*SHAPE_METRICS, "plan_time_s", "final_latent_cost")
PAPER_TABLE1 = {  # "Learning and planning within a deformable world model", Table 1 (their simulator's units)
    "paper: learned embeddings": {"chamfer": 0.0291, "image_mse": 0.209},
    "paper: DINOv2": {"chamfer": 0.0345, "image_mse": 0.250},
}


def summarize(per_goal: list[dict]) -> tuple[dict, dict]:
    """Mean and (population) std over goals of every metric present; None where absent."""
    mean, std = {}, {}
    for key in METRICS:
        vals = [g[key] for g in per_goal if g.get(key) is not None]
        mean[key] = float(np.mean(vals)) if vals else None
        std[key] = float(np.std(vals)) if vals else None
    return mean, std


def write_results_json(path: Path, results: dict) -> Path:
    atomic_write_text(Path(path), json.dumps(results, indent=2, default=_json_default) + "\n")
    return Path(path)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _fmt(mean, std, digits: int = 4) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    return f"{mean:.{digits}g} ± {std:.2g}"


def results_table(results: dict) -> str:
    """Markdown table: planners first (Table 1's rows), then the baselines."""
    lines = [
        "| Method | CD (squared, m²) ↓ | CD (mean-L2, m) ↓ | Image MSE ↓ | Plan time (s) | Final latent cost |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in results["methods"].items():
        mu, sd = m["mean"], m["std"]
        lines.append(
            f"| {name} | {_fmt(mu['chamfer_sq'], sd['chamfer_sq'])} | {_fmt(mu['chamfer_l2'], sd['chamfer_l2'])} | "
            f"{_fmt(mu['image_mse'], sd['image_mse'])} | {_fmt(mu['plan_time_s'], sd['plan_time_s'], 3)} | "
            f"{_fmt(mu['final_latent_cost'], sd['final_latent_cost'])} |"
        )
    return "\n".join(lines)


def mpc_words(cfg: dict) -> str:
    if not cfg["mpc"]:
        return "open loop"
    extras = [w for k, w in (("mpc_history", "the frames and grips so far"),
                             ("mpc_warm_start", "the previous plan's remaining grips")) if cfg.get(k)]
    grips = f", {cfg['mpc_grips']} grips, each replan {cfg['horizon']} ahead at most" if cfg.get("mpc_grips", cfg["horizon"]) != cfg["horizon"] else ""
    return "MPC (replan after every grip" + (f", from {' and '.join(extras)}" if extras else "") + grips + ")"


def results_markdown(results: dict) -> str:
    cfg = results["config"]
    gs = results["goal_set"]
    paper = "\n".join(f"| {k} | {v['chamfer']} | {v['image_mse']} |" for k, v in PAPER_TABLE1.items())
    return f"""# Goal-reaching evaluation

{len(gs['seeds'])} goals (seeds {gs['seeds'][0]}..{gs['seeds'][-1]}, {gs['min_grips']}-{gs['max_grips']} grips each,
{gs['n_particles']} particles), {mpc_words(cfg)};
mean ± population std over goals. Random: mean of {cfg['random_draws']} draws per goal from the training distribution.
Replay executes the goal's own grips (about 0 when the simulator is deterministic).

{results_table(results)}

Chamfer distance sums the two directional means of nearest-neighbour distances (squared for
"squared", plain L2 for "mean-L2", the RoboCraft/DINO-WM form); particles in metres. Image MSE
on the {cfg['image_size']}px images with pixels in [0, 1].

For reference, the paper's Table 1 (its own simulator and units, not directly comparable):

| Paper | CD | MSE |
|---|---|---|
{paper}
"""


def write_results_md(path: Path, results: dict) -> Path:
    atomic_write_text(Path(path), results_markdown(results))
    return Path(path)


def make_figure(path: Path, goal_images: list[np.ndarray], achieved: dict[str, list[np.ndarray]], results: dict) -> Path:
    """Left: one row per goal (goal image, then each method's final image). Right: CD bar chart."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(achieved)
    n_goals, n_cols = len(goal_images), 1 + len(methods)
    fig = plt.figure(figsize=(1.6 * n_cols + 4.5, 1.6 * n_goals + 0.6), constrained_layout=True)
    grid = fig.add_gridspec(n_goals, n_cols + 3)
    for k in range(n_goals):
        for c in range(n_cols):
            ax = fig.add_subplot(grid[k, c])
            ax.imshow(goal_images[k] if c == 0 else achieved[methods[c - 1]][k])
            ax.set_xticks([]), ax.set_yticks([])
            if k == 0:
                ax.set_title("goal" if c == 0 else methods[c - 1].replace("@", "\n@"), fontsize=7)  # long names: two lines
            if c == 0:
                ax.set_ylabel(f"goal {k}", fontsize=7)
            else:
                cd = results["methods"][methods[c - 1]]["per_goal"][k]["chamfer_l2"]
                ax.set_xlabel(f"CD {cd:.4f}", fontsize=6)
    ax = fig.add_subplot(grid[:, n_cols:])
    names = list(results["methods"])
    means = [results["methods"][n]["mean"]["chamfer_l2"] for n in names]
    stds = [results["methods"][n]["std"]["chamfer_l2"] for n in names]
    ax.bar(range(len(names)), means, yerr=stds, capsize=3, color="#e0b020", edgecolor="#805f00")
    ax.set_xticks(range(len(names)), names, rotation=40, ha="right", fontsize=7)
    ax.set_ylabel("Chamfer distance, mean-L2 (m)")
    ax.set_title("final shape vs goal (mean ± std over goals)", fontsize=8)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
