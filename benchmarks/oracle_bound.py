"""The physics oracle's figures on saved goal sets: CEM on the true simulator (eval/oracle.py).

    python benchmarks/oracle_bound.py GOALS_DIR [GOALS_DIR ...] --num 5 --samples 16 --iterations 5 \
        --out outputs/oracle.json

Per goal: the oracle's Chamfer distance (mean-L2, m), no-op's, the grips simulated, the wall
time, the budget and the machine (threads, scenes simulated at once); written after every goal
(a long run keeps what finished) and printed as a table. The goal sets carry their simulator
settings, so no dataset or checkpoint is needed.

With `--latent_cost CHECKPOINT` the search scores candidates by that world model's own planning
cost (policy.latent_cost) of their true rendered images instead of the Chamfer distance: CEM with
perfect dynamics and the model's cost. Set beside the Chamfer oracle and the model, it splits the
model's gap into what the cost (the encoder and a top-down image) loses and what the dynamics loses.
`--image_cost` and `--height_cost` score by the true images' RGB or height-map MSE to the goal's:
what a top-down colour or depth camera can tell with perfect dynamics. `--prior DATASET` scores the
dataset's train-split grip windows before CEM's first iteration, as the world model's planner does
with `policy.cem_prior` (the model's own search, with perfect dynamics); one `--out` file holds one
budget and cost (a different one is refused).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from deform_dataset.sim import PlasticineSim
from eval.goals import GoalSet
from eval.metrics import chamfer_both
from eval.oracle import OracleArgs, execute_batched, oracle_plan, oracle_prior, oracle_sim
from eval.rollout import clip_to_workspace
from eval.settings import load_settings
from latent_cost_alignment import views  # benchmarks/ is the script's folder, so on sys.path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("goals", nargs="+")
    ap.add_argument("--num", type=int, default=5, help="NUM goals of each set, from --start")
    ap.add_argument("--start", type=int, default=0, help="the first goal's position in each set")
    ap.add_argument("--horizon", type=int, default=3)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--elites", type=int, default=4)
    ap.add_argument("--keep_elites", type=int, default=None, help="elites that compete again in the next "
                    "iteration (default: every elite, as the policy's planner; 0: classic CEM)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=16, help="candidates simulated at once")
    ap.add_argument("--latent_cost", metavar="CHECKPOINT", help="score by this policy's latent cost of the "
                    "rendered candidates (a training run folder or its pretrained_model)")
    ap.add_argument("--image_cost", action="store_true", help="score by the image MSE of the rendered "
                    "candidates to the goal image (224 px, the metric's): what the top-down image alone can tell")
    ap.add_argument("--height_cost", action="store_true", help="score by the MSE of the renderer's height map "
                    "(224 px) to the goal's: what a top-down depth camera could tell")
    ap.add_argument("--prior", metavar="DATASET", help="score this deform-export dataset's train-split grip "
                    "windows first, as the world model's planner does with policy.cem_prior")
    ap.add_argument("--out", default="outputs/oracle.json")
    a = ap.parse_args()
    if sum([a.image_cost, a.height_cost, bool(a.latent_cost)]) > 1:
        ap.error("--image_cost, --height_cost and --latent_cost: choose one cost")
    policy = latent_policy(a.latent_cost) if a.latent_cost else None
    args = OracleArgs(enabled=True, samples=a.samples, iterations=a.iterations, elites=a.elites,
                      keep_elites=a.keep_elites, scenes=a.scenes, prior=a.prior)
    prior = oracle_prior(args, a.horizon)
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    machine = f"{platform.processor() or platform.machine()}, {a.threads} Taichi thread(s), {args.scenes} scenes"
    budget = {"samples": a.samples, "iterations": a.iterations, "elites": a.elites, "horizon": a.horizon,
              "keep_elites": args.kept_elites()} | (
        {"prior": a.prior, "prior_windows": len(prior)} if prior is not None else {})
    cost_name = (f"latent cost of {a.latent_cost}" if policy else "image_mse" if a.image_cost else
                 "height_mse" if a.height_cost else "chamfer_l2")
    for key, value in (("budget", budget), ("cost", cost_name)):  # one file, one search
        if results.get(key, value) != value:
            raise SystemExit(f"{out} holds goals planned with {key} {results[key]}, not {value}: choose another --out")
    results["budget"], results["cost"] = budget, cost_name
    sim = viewer = None
    for folder in a.goals:
        gs = GoalSet.load(folder)
        if sim is None:
            st = load_settings(goal_set=gs, goals_where=folder, overrides={"sim": {"num_threads": a.threads}})
            sim = oracle_sim(st.sim, st.grip, st.render, args)
            viewer = PlasticineSim(st.sim, st.grip, st.render) if a.height_cost else None  # renders the goals
        rows = results.setdefault(str(folder), {})
        for g in gs.goals[a.start: a.start + a.num]:
            if str(g.index) in rows:
                continue
            sim.reset()
            start = sim.snapshot()
            noop = chamfer_both(sim.particles(), g.particles)["chamfer_l2"]
            t0 = time.perf_counter()
            cost = (latent_batch_cost(policy, g.image_224, st.render.out_size) if policy is not None else
                    image_batch_cost(g.image_224) if a.image_cost else
                    height_batch_cost(views(viewer, g.particles, g.image_224.shape[0])[1]) if a.height_cost else None)
            res = oracle_plan(sim, start, g.particles, a.horizon, args, batch_cost=cost, prior=prior)
            if cost is not None:  # scored by another cost: measure the plan's Chamfer distance
                plan = [clip_to_workspace(x, sim.grip_cfg) for x in res["actions"]]
                res["search_cost"], res["cost"] = res["cost"], chamfer_both(
                    execute_batched(sim, start, [plan])[0], g.particles)["chamfer_l2"]
            rows[str(g.index)] = {"machine": machine, "budget": results["budget"], "seed": g.seed,
                                  "grips": len(g.actions), "oracle_chamfer_l2": res["cost"],
                                  "noop_chamfer_l2": noop, "actions": res["actions"].tolist(),
                                  "cem_costs": res["cem_costs"].tolist(), "prior_cost": res["prior_cost"],
                                  "grips_simulated": res["grips_simulated"],
                                  "wall_s": time.perf_counter() - t0} | (
                                  {"search_cost": res["search_cost"]} if cost is not None else {})
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=1))
            print(f"{folder} goal {g.index}: oracle {res['cost']:.4f} noop {noop:.4f} "
                  f"({res['cost'] / noop:.2f}x) in {time.perf_counter() - t0:.0f} s", flush=True)
    for folder in a.goals:
        rows = results[str(folder)].values()
        o = sum(r["oracle_chamfer_l2"] for r in rows) / len(rows)
        n = sum(r["noop_chamfer_l2"] for r in rows) / len(rows)
        print(f"{folder}: {len(rows)} goals, oracle mean {o:.4f} m, noop {n:.4f} m, oracle / noop {o / n:.3f}")


def latent_policy(path: str):
    from eval.evaluate import resolve_checkpoint
    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    return DeformWMPolicy.from_pretrained(str(resolve_checkpoint(path))).eval()


def image_batch_cost(goal_image):
    """batch_cost for oracle_plan: image MSE of each scene's rendered image to the goal image."""
    from deform_dataset.render import downsample
    from eval.metrics import image_mse

    def cost(sim, n: int) -> list[float]:
        return [image_mse(downsample(sim.render(k), goal_image.shape[0]), goal_image) for k in range(n)]

    return cost


def height_map(sim, size: int, scene: int = 0):
    """The renderer's smoothed height map (m) of a scene, downsampled like the images (render() fills it)."""
    from deform_dataset.render import downsample

    sim.render(scene)
    return downsample(sim.renderer.smooth.to_numpy(), size)


def height_batch_cost(goal):
    """batch_cost for oracle_plan: height-map MSE of each scene to the goal's (size as the goal's)."""
    def cost(sim, n: int) -> list[float]:
        return [float(((height_map(sim, goal.shape[0], k) - goal) ** 2).mean()) for k in range(n)]

    return cost


def latent_batch_cost(policy, goal_image, out_size: int):
    """batch_cost for oracle_plan: the policy's latent cost of each scene's rendered image."""
    import numpy as np

    from deform_dataset.render import downsample

    z_goal = policy.encode(goal_image[None])

    def cost(sim, n: int) -> list[float]:
        images = np.stack([downsample(sim.render(k), out_size) for k in range(n)])
        return policy.latent_cost(policy.encode(images), z_goal).tolist()

    return cost


if __name__ == "__main__":
    main()
