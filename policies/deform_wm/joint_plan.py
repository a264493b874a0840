"""One CEM plan scored by several world models at once, e.g. one configuration trained with
several seeds. A candidate's cost is the members' mean of their own latent cost, each divided by
that member's cost of the current state (the members' latent spaces differ, and this puts them on
one scale: 1 = no closer than doing nothing). A plan must then look good to every model, so an
error of one model alone (what CEM exploits in a single model) no longer decides it.

The members must plan in the same action space (one dataset's action range); the first member's
CEM settings, seed, prior proposals and gradient steps drive the search.
"""

from __future__ import annotations

import time

import numpy as np
import torch


def check_members(policies) -> None:
    if len(policies) < 2:
        raise ValueError(f"a joint plan needs at least 2 policies, got {len(policies)}")
    lead = policies[0]
    for k, p in enumerate(policies[1:], start=1):
        for name in ("action_low", "action_high"):
            if not torch.equal(getattr(p, name).cpu(), getattr(lead, name).cpu()):
                raise ValueError(f"joint plan: policy {k} has {name}={getattr(p, name).tolist()}, policy 0 has "
                                 f"{getattr(lead, name).tolist()}: the members must share one dataset's action range")


@torch.no_grad()
@torch.inference_mode(False)  # the gradient steps need tensors autograd can save, whoever calls it
def plan_jointly(policies, current_images, goal_images, horizon: int | None = None, *, history_images=None,
                 history_actions=None, init_actions=None, progress: str | None = None) -> tuple[np.ndarray, dict]:
    """Like DeformWMPolicy.plan (the history, the warm start and the bar included), for B problems at once;
    ``final_cost`` is the members' mean relative cost of the plan."""
    check_members(policies)
    t0 = time.perf_counter()
    lead = policies[0]
    horizon = horizon or lead.config.horizon
    members = []
    for p in policies:
        z_hist, a_hist = p.latent_history(current_images, history_images, history_actions)
        zg = p.encode(goal_images)
        if z_hist.shape[0] != zg.shape[0]:
            raise ValueError(f"plan_jointly: {z_hist.shape[0]} current images but {zg.shape[0]} goal images")
        start_cost = p.latent_cost(z_hist[:, -1], zg).clamp_min(1e-12)  # (B,)
        members.append((p.planning_cost(z_hist, a_hist, zg, horizon), start_cost))

    def cost_fn(candidates):
        return torch.stack([fn(candidates) / ref[:, None].to(candidates.device) for fn, ref in members]).mean(0)

    b = members[0][1].shape[0]
    res = lead.run_cem(cost_fn, b, horizon, lead.warm_start_mean(init_actions, b, horizon), progress)
    plan, cost = res.best_actions, res.best_cost
    if lead.config.cem_grad_steps:  # down the gradient of every member's relative cost at once
        plan, cost = lead.refine_by_gradient(cost_fn, *lead.gradient_starts(res), progress)
    actions = lead.unnormalize_actions(plan).cpu().numpy().astype(np.float32)
    return actions, {"cem_costs": res.iteration_costs.cpu().numpy(), "final_cost": cost.cpu().numpy(),
                     "plan_time_s": time.perf_counter() - t0}


class JointPlanner:
    """Several policies as one planner with a policy's ``plan()``, ``config`` and ``device`` (the first
    one's, which drives CEM), so deform-eval runs it like any checkpoint, open loop or with MPC."""

    def __init__(self, policies):
        check_members(policies)
        self.policies, self.config, self.device = list(policies), policies[0].config, policies[0].device

    def plan(self, current_images, goal_images, horizon: int | None = None, **replanning) -> tuple[np.ndarray, dict]:
        return plan_jointly(self.policies, current_images, goal_images, horizon, **replanning)
