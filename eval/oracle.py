"""The physics oracle: CEM whose cost is the true simulator's Chamfer distance to the goal.

It answers how close a plan gets with a perfect model and the same search (samples x iterations
x horizon) as the world model: the upper bound that `model / oracle` is measured against. Every
candidate is executed from a snapshot of the start state, exactly as an evaluation executes a
plan (clipped to the workspace in float64, then `sim.grip`), and the simulator is deterministic,
so the cost the oracle reports is the Chamfer distance its executed plan measures.

It searches the box of the training distribution (x, y over the workspace, z over
`sample_z_range`, r over `r_range`), the box the world model's CEM searches through the
dataset's action min/max. Cost: samples x iterations x horizon simulated grips per goal, run
`scenes` candidates at a time in one batched simulator (`PlasticineSim(scenes=...)`: each scene's
result is bit-identical to simulating it alone, so batching changes the time, not the plan).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eval.metrics import chamfer_both
from eval.rollout import clip_to_workspace
from policies.deform_wm.planner import cem_plan


@dataclass
class OracleArgs:
    enabled: bool = False  # --oracle.enabled=true: expensive (samples x iterations x horizon grips per goal)
    samples: int = 16
    iterations: int = 5
    elites: int = 4
    # elites that compete again in the next iteration; None: every elite, as the policy's default
    # cem_keep_elites, so that model / oracle compares one search (0: classic CEM, the default until 2026-12-20)
    keep_elites: int | None = None
    seed: int = 0
    scenes: int = 16  # candidates simulated at once (a scene axis in the kernels); <= samples is used
    # A deform-export dataset whose train-split grip windows are scored first, as policy.cem_prior
    # does for the world model: the bound of a planner with the data prior (+ P x horizon grips).
    prior: str | None = None

    def kept_elites(self) -> int:
        """keep_elites resolved: None keeps every elite."""
        return self.elites if self.keep_elites is None else self.keep_elites

    def validate(self) -> None:
        for name in ("samples", "iterations", "elites", "scenes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--oracle.{name}={getattr(self, name)}: expected >= 1")
        if self.elites > self.samples:
            raise ValueError(f"--oracle.elites={self.elites}: expected <= --oracle.samples={self.samples}")
        if not 0 <= self.kept_elites() <= self.elites:
            raise ValueError(f"--oracle.keep_elites={self.keep_elites}: expected 0..--oracle.elites={self.elites}")
        if self.prior is not None and not (Path(self.prior) / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"--oracle.prior={self.prior}: not a LeRobot dataset (no meta/info.json); "
                                    "expected a deform-export dataset, whose train-split grips are proposed")


def search_box(grip_cfg) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([grip_cfg.x_range[0], grip_cfg.y_range[0], grip_cfg.sample_z_range[0], grip_cfg.r_range[0]])
    hi = np.array([grip_cfg.x_range[1], grip_cfg.y_range[1], grip_cfg.sample_z_range[1], grip_cfg.r_range[1]])
    return lo, hi


_SEARCH_SIMS: dict[str, object] = {}


def oracle_sim(sim_cfg, grip_cfg, render_cfg, args: OracleArgs):
    """The batched simulator the oracle searches with: min(scenes, samples) scenes. One per
    setting and process (both suites of a deform-eval share it: its kernels compile once);
    oracle_plan restores its start state before every batch."""
    from deform_dataset.sim import PlasticineSim

    scenes = min(args.scenes, args.samples)
    key = repr((sim_cfg, grip_cfg, render_cfg, scenes))
    if key not in _SEARCH_SIMS:
        _SEARCH_SIMS[key] = PlasticineSim(sim_cfg, grip_cfg, render_cfg, scenes=scenes)
    return _SEARCH_SIMS[key]


def execute_batched(sim, start, plans, where: str = "", on_batch=None) -> list[np.ndarray]:
    """End particles of each plan (equal-length sequences of in-workspace grips) executed from the
    snapshot `start`, sim.scenes plans at a time; a short last batch repeats its last plan.
    on_batch(n) runs after each batch of n plans."""
    ends = []
    for first in range(0, len(plans), sim.scenes):
        chunk = plans[first:first + sim.scenes]
        batch = chunk + chunk[-1:] * (sim.scenes - len(chunk))
        sim.restore(start)
        for t in range(len(chunk[0])):
            sim.grip_all([plan[t] for plan in batch], where=f"{where} {first}-{first + len(chunk) - 1}, grip {t + 1}")
        ends += list(sim.all_particles()[: len(chunk)])
        if on_batch is not None:
            on_batch(len(chunk))
    return ends


def oracle_prior(args: OracleArgs, horizon: int) -> np.ndarray | None:
    """(P, horizon, 4) world-unit grip windows of --oracle.prior's train split, or None."""
    if args.prior is None:
        return None
    from policies.deform_wm.action_prior import grip_windows

    return np.asarray(grip_windows(args.prior, None, horizon), dtype=np.float64)


def oracle_plan(sim, start, goal_particles: np.ndarray, horizon: int, args: OracleArgs, progress=None,
                batch_cost=None, prior: np.ndarray | None = None) -> dict:
    """CEM over `horizon` grips from the simulator snapshot `start` toward `goal_particles`,
    simulating `sim.scenes` candidates at a time. Returns {"actions" (T, 4) float64, "cost"
    (chamfer_l2 of the executed best plan), "cem_costs" (iterations,) best cost per iteration,
    "prior_cost" (the best prior window's cost, or None), "grips_simulated"}. batch_cost(sim, n)
    -> n costs replaces the Chamfer distance: it scores the first n scenes right after each batch
    (e.g. a world model's latent cost of their rendered images: CEM with perfect dynamics and the
    model's cost); "cost" is then that cost.
    prior: (P, horizon, 4) grip sequences (world units, inside the search box) scored before the
    first iteration; CEM starts at their elites (cem_plan's prior)."""
    args.validate()
    lo, hi = search_box(sim.grip_cfg)
    simulated = 0
    if prior is not None:
        prior = np.asarray(prior, dtype=np.float64)
        if prior.ndim != 3 or prior.shape[1:] != (horizon, 4) or len(prior) < 1:
            raise ValueError(f"oracle prior of shape {prior.shape}: expected (>= 1, horizon={horizon}, 4)")
        outside = np.argwhere((prior < lo - 1e-6) | (prior > hi + 1e-6))
        if len(outside):
            k, t, i = outside[0]
            raise ValueError(f"oracle prior window {k} grip {t}: {'xyzr'[i]}={prior[k, t, i]:.4f} outside the search "
                             f"box [{lo[i]:.4f}, {hi[i]:.4f}] (the goals' grip settings); {len(outside)} values outside")

    def to_world(normalised: torch.Tensor) -> np.ndarray:
        return lo + (normalised.double().numpy() + 1) / 2 * (hi - lo)

    def cost_fn(candidates: torch.Tensor) -> torch.Tensor:  # (1, S, T, 4) -> (1, S)
        nonlocal simulated
        plans = [[clip_to_workspace(a, sim.grip_cfg) for a in to_world(plan)] for plan in candidates[0]]
        scored = []

        def on_batch(n: int) -> None:
            if batch_cost is not None:
                scored.extend(batch_cost(sim, n))
            if progress is not None:
                progress(n)

        ends = execute_batched(sim, start, plans, "oracle candidates", on_batch)
        simulated += len(plans) * horizon
        if batch_cost is None:
            scored = [chamfer_both(e, goal_particles)["chamfer_l2"] for e in ends]
        return torch.tensor(scored, dtype=torch.float64)[None]

    gen = torch.Generator().manual_seed(args.seed)
    proposals = None if prior is None else torch.from_numpy(2 * (prior - lo) / (hi - lo) - 1)[None]
    res = cem_plan(cost_fn, 1, horizon, 4, samples=args.samples, iterations=args.iterations, elites=args.elites,
                   generator=gen, prior=proposals, keep_elites=args.kept_elites())
    sim.restore(start)
    return {"actions": to_world(res.best_actions[0]), "cost": float(res.best_cost[0]),
            "cem_costs": res.iteration_costs[0].numpy(), "grips_simulated": simulated,
            "prior_cost": None if res.prior_cost is None else float(res.prior_cost[0])}
