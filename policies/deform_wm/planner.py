"""Cross-Entropy Method over action sequences, batched over problems (goals) and samples.

Works in normalised action space where the dataset's action range is the box [-1, 1]^A:
samples are Gaussian around a per-problem mean and clipped to the box, so every evaluated
plan is a legal grip sequence. Each iteration evaluates all B x S sequences with ONE call of
``cost_fn`` (the caller batches the rollouts), keeps the top-k elites, and refits mean/std.
Sample 0 of every iteration is the current mean itself, so the mean is always scored.
With ``keep_elites=K`` the best K elites of an iteration (or of the prior) compete again in the
next, at their known cost (iCEM's elite reuse, Pinneri et al. 2020; the cost is deterministic, so
they are not scored again): a poor draw of 16 samples can no longer move the Gaussian away from
sequences already found, and the search costs the same number of rollouts.
Returns the plan, its cost and the final mean (for warm-starting the next call). The plan is
``pick="best"``, the lowest-cost sequence seen over all iterations, or ``pick="mean"``, the
final mean (scored with one more call): with a learned cost the single best of hundreds of
samples is also the one whose cost is most underestimated (the winner's curse), and the mean
of the elites averages that error out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tqdm import tqdm

CEM_PICKS = ("best", "mean")


@dataclass
class CEMResult:
    best_actions: torch.Tensor  # (B, T, A) normalised: the plan (lowest cost seen, or the final mean)
    best_cost: torch.Tensor  # (B,) its cost
    iteration_costs: torch.Tensor  # (B, iterations): best elite cost of each iteration
    mean: torch.Tensor  # (B, T, A) final mean, for a warm start
    std: torch.Tensor  # (B, T, A)
    prior_cost: torch.Tensor | None = None  # (B,) the best proposal's cost, when a prior was scored
    elites: torch.Tensor | None = None  # (B, K, T, A) the last iteration's elites (the prior's with 0), best first
    elite_cost: torch.Tensor | None = None  # (B, K) their costs


@torch.no_grad()
def cem_plan(cost_fn, n_problems: int, horizon: int, action_dim: int, *, samples: int = 16,
             iterations: int = 20, elites: int = 4, init_mean: torch.Tensor | None = None,
             init_std: float = 1.0, min_std: float = 0.05, momentum: float = 0.0, pick: str = "best",
             device: torch.device | str = "cpu", generator: torch.Generator | None = None,
             prior: torch.Tensor | None = None, keep_elites: int = 0, progress: str | None = None) -> CEMResult:
    """cost_fn: (B, S, T, A) normalised actions in [-1, 1] -> (B, S) costs (lower is better).
    progress: a tqdm bar over the iterations with this description (None: no bar).
    prior: (B, P, T, A) normalised proposals scored before the first iteration; the Gaussian starts at
    the best min(elites, P) of them. iterations=0 with a prior returns its lowest-cost proposal: the
    model only ranks sequences that were executed in the data, and never proposes one of its own."""
    if pick not in CEM_PICKS:
        raise ValueError(f"pick={pick!r}: expected one of {CEM_PICKS}")
    if not 0 <= keep_elites <= elites:
        raise ValueError(f"cem_plan: keep_elites={keep_elites}: expected 0..elites={elites}")
    if iterations < 0 or (iterations == 0 and (prior is None or pick == "mean")):
        raise ValueError(f"cem_plan: iterations={iterations} with pick={pick!r} and "
                         f"{'no' if prior is None else 'a'} prior: expected >= 1, or 0 with a prior and pick='best'")
    shape = (n_problems, horizon, action_dim)
    mean = torch.zeros(shape, device=device) if init_mean is None else init_mean.to(device).clone()
    std = torch.full(shape, float(init_std), device=device)
    best_actions, best_cost = mean.clamp(-1, 1).clone(), torch.full((n_problems,), float("inf"), device=device)
    history, prior_cost, elite, elite_cost = [], None, None, None
    kept, kept_cost = mean.new_zeros(n_problems, 0, *shape[1:]), best_cost.new_zeros(n_problems, 0)
    rows = torch.arange(n_problems, device=device)
    if prior is not None:
        if prior.shape[0] != n_problems or prior.shape[2:] != shape[1:] or prior.shape[1] < 1:
            raise ValueError(f"cem_plan: prior of shape {tuple(prior.shape)}: expected ({n_problems}, >= 1, "
                             f"{horizon}, {action_dim})")
        proposals = prior.to(device).clamp(-1.0, 1.0)
        k = min(elites, proposals.shape[1])
        elite_cost, elite_idx = cost_fn(proposals).float().topk(k, dim=1, largest=False)
        elite = proposals[rows[:, None], elite_idx]
        best_cost, best_actions = elite_cost[:, 0].clone(), elite[:, 0].clone()
        prior_cost = best_cost.clone()
        mean = elite.mean(dim=1)
        std = (elite.std(dim=1, unbiased=False) if k > 1 else std).clamp_min(min_std)  # one proposal: init_std
        kept, kept_cost = elite[:, :keep_elites], elite_cost[:, :keep_elites].float()
    for _ in tqdm(range(iterations), desc=progress, unit="it", leave=False, disable=progress is None):
        noise = torch.randn((n_problems, samples, *shape[1:]), device=device, generator=generator)
        noise[:, 0] = 0.0  # sample 0 = the mean
        candidates = (mean[:, None] + std[:, None] * noise).clamp(-1.0, 1.0)
        costs = cost_fn(candidates).float()  # (B, S)
        pool, pool_cost = torch.cat([candidates, kept], dim=1), torch.cat([costs, kept_cost], dim=1)
        elite_cost, elite_idx = pool_cost.topk(elites, dim=1, largest=False)  # sorted ascending
        elite = pool[rows[:, None], elite_idx]  # (B, K, T, A)
        kept, kept_cost = elite[:, :keep_elites], elite_cost[:, :keep_elites]
        improved = elite_cost[:, 0] < best_cost
        best_cost = torch.where(improved, elite_cost[:, 0], best_cost)
        best_actions[improved] = elite[improved, 0]
        history.append(elite_cost[:, 0])
        new_std = elite.std(dim=1, unbiased=False) if elites > 1 else torch.zeros_like(std)
        mean = momentum * mean + (1 - momentum) * elite.mean(dim=1)
        std = (momentum * std + (1 - momentum) * new_std).clamp_min(min_std)
    if pick == "mean":
        best_actions = mean.clamp(-1.0, 1.0)
        best_cost = cost_fn(best_actions[:, None]).float()[:, 0]
    iteration_costs = torch.stack(history, dim=1) if history else best_cost.new_zeros(n_problems, 0)
    return CEMResult(best_actions, best_cost, iteration_costs, mean, std, prior_cost, elite, elite_cost)
