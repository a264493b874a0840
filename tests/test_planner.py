"""CEM planner: finds known optima, respects bounds, batches goals; the policy's plan API."""

import json

import numpy as np
import pytest
import torch

from tests.wm_fixtures import tiny_config, tiny_grip_dataset  # noqa: F401

from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
from policies.deform_wm.planner import cem_plan

torch.set_num_threads(2)


def test_cem_finds_known_optimum_for_several_problems_at_once():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(3, 4, 2, generator=g) * 1.6 - 0.8  # (B=3 problems, T=4, A=2), inside the box
    calls = []

    def cost(actions):  # (B, S, T, A) -> (B, S)
        calls.append(actions.shape)
        return (actions - target[:, None]).pow(2).sum(dim=(2, 3))

    res = cem_plan(cost, 3, 4, 2, samples=64, iterations=30, elites=8, generator=g)
    assert len(calls) == 30 and all(c == (3, 64, 4, 2) for c in calls)  # one batched call per iteration
    torch.testing.assert_close(res.best_actions, target, atol=0.05, rtol=0)
    assert res.iteration_costs.shape == (3, 30)
    assert (res.iteration_costs[:, -1] < res.iteration_costs[:, 0]).all()
    torch.testing.assert_close(res.best_cost, cost(res.best_actions[:, None])[:, 0])


def test_cem_respects_bounds_when_the_optimum_is_outside():
    target = torch.tensor([3.0, -2.0, 0.5])  # the box optimum is (1, -1, 0.5)
    seen = []

    def cost(actions):
        seen.append(actions)
        return (actions - target).pow(2).sum(dim=(2, 3))

    res = cem_plan(cost, 1, 2, 3, samples=32, iterations=30, elites=4, init_std=2.0,
                   generator=torch.Generator().manual_seed(1))
    every = torch.cat([s.reshape(-1, 3) for s in seen])
    assert every.min() >= -1.0 and every.max() <= 1.0
    torch.testing.assert_close(res.best_actions[0], torch.tensor([[1.0, -1.0, 0.5]] * 2), atol=0.05, rtol=0)


def test_warm_start_uses_the_given_mean():
    target = torch.full((1, 2, 4), 0.7)

    def cost(actions):
        return (actions - target[:, None]).pow(2).sum(dim=(2, 3))

    res = cem_plan(cost, 1, 2, 4, samples=4, iterations=1, elites=1, init_mean=target.clone(), init_std=0.5)
    assert res.best_cost.item() == pytest.approx(0.0, abs=1e-9)  # sample 0 is the (warm) mean


def test_pick_mean_returns_the_final_mean_with_its_own_cost():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(4, 3, 4, generator=g) * 1.2 - 0.6
    calls = []

    def cost(actions):
        calls.append(actions.shape[1])
        return (actions - target[:, None]).pow(2).sum(dim=(2, 3))

    kw = dict(samples=8, iterations=3, elites=2)
    best = cem_plan(cost, 4, 3, 4, generator=torch.Generator().manual_seed(1), **kw)
    mean = cem_plan(cost, 4, 3, 4, pick="mean", generator=torch.Generator().manual_seed(1), **kw)
    torch.testing.assert_close(mean.mean, best.mean)  # the same search, only the answer differs
    torch.testing.assert_close(mean.best_actions, mean.mean.clamp(-1, 1))
    assert not torch.equal(mean.best_actions, best.best_actions)
    assert calls == [8] * 3 + [8] * 3 + [1]  # the mean is scored once more, as one sample per problem
    torch.testing.assert_close(mean.best_cost, cost(mean.best_actions[:, None])[:, 0])
    with pytest.raises(ValueError, match="pick='last'"):
        cem_plan(cost, 1, 3, 4, pick="last")


def test_prior_proposals_are_scored_first_and_start_the_gaussian():
    target = torch.tensor([[[0.9, -0.9], [0.2, 0.4]]])  # (B=1, T=2, A=2), far from CEM's centre start
    calls = []

    def cost(actions):
        calls.append(actions)
        return (actions - target[:, None]).pow(2).sum(dim=(2, 3))

    near = target + 0.01 * torch.tensor([[[1.0, -1.0], [1.0, 1.0]]])
    prior = torch.cat([torch.zeros(1, 5, 2, 2), near[:, None], (near + 0.02)[:, None]], dim=1)  # (1, 7, 2, 2)
    res = cem_plan(cost, 1, 2, 2, samples=4, iterations=1, elites=2, min_std=0.0, prior=prior,
                   generator=torch.Generator().manual_seed(0))
    assert [c.shape[1] for c in calls] == [7, 4]  # one extra call for the 7 proposals, then the iterations
    assert res.best_cost.item() <= cost(near[:, None]).item() + 1e-9  # the best proposal is kept
    torch.testing.assert_close(res.prior_cost, cost(prior).min(dim=1).values)  # and its cost reported
    # the first iteration's Gaussian sits at the 2 elite proposals: its mean (sample 0) is between them
    torch.testing.assert_close(calls[1][0, 0], near[0] + 0.01)
    with pytest.raises(ValueError, match="prior of shape"):
        cem_plan(cost, 1, 2, 2, samples=4, iterations=1, elites=2, prior=prior[:, :, :1])
    one = cem_plan(cost, 1, 2, 2, samples=4, iterations=1, elites=2, prior=prior[:, -2:-1])  # fewer than elites
    assert one.best_cost.item() <= cost(near[:, None]).item() + 1e-9


def test_kept_elites_compete_again_at_their_known_cost():
    """keep_elites=K: an iteration's best K elites join the next iteration's samples without being
    scored again. With a cost that only the prior's proposals score well, classic CEM (K=0) drifts to
    the new samples' mean after one iteration; with all elites kept the Gaussian stays at the
    proposals, and both make the same cost calls."""
    prior = torch.rand(1, 6, 2, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    order = torch.tensor([3, 0, 5, 1, 4, 2])  # proposal 3 is the best, then 0, ...
    calls = {}

    def cost(actions, key):
        calls.setdefault(key, []).append(actions.shape[1])
        match = (actions[:, :, None] - prior[:, None]).abs().amax(dim=(3, 4)) < 1e-7  # (B, S, P)
        rank = torch.where(match, order.argsort()[None, None].float(), torch.tensor(100.0)).amin(dim=2)
        return rank + 1e-3 * actions.pow(2).sum(dim=(2, 3))  # new samples: >= 100, ordered by their norm

    runs = {k: cem_plan(lambda a, k=k: cost(a, k), 1, 2, 2, samples=5, iterations=3, elites=2, keep_elites=k,
                        prior=prior, generator=torch.Generator().manual_seed(0)) for k in (0, 1, 2)}
    assert calls[0] == calls[1] == calls[2] == [6, 5, 5, 5]  # the kept elites cost no rollouts
    best_two = prior[0, [3, 0]]
    torch.testing.assert_close(runs[2].mean[0], best_two.mean(dim=0))  # the Gaussian never left them
    assert (runs[0].mean[0] - best_two.mean(dim=0)).abs().max() > 1e-3  # classic CEM moved to new samples
    for k in (0, 1, 2):
        torch.testing.assert_close(runs[k].best_actions[0], prior[0, 3])  # the best proposal is the plan
    assert (runs[1].iteration_costs < 100).all() and (runs[0].iteration_costs >= 100).all()
    with pytest.raises(ValueError, match="keep_elites=3: expected 0..elites=2"):
        cem_plan(lambda a: cost(a, "x"), 1, 2, 2, samples=5, iterations=1, elites=2, keep_elites=3)
    with pytest.raises(ValueError, match="policy.cem_keep_elites=3: expected 0..cem_elites=2"):
        tiny_config(cem_keep_elites=3)


def test_zero_iterations_execute_the_best_ranked_proposal():
    target = torch.tensor([[[0.5, -0.5]], [[-0.3, 0.1]]])  # (B=2, T=1, A=2)
    calls = []

    def cost(actions):
        calls.append(actions.shape[1])
        return (actions - target[:, None]).pow(2).sum(dim=(2, 3))

    prior = torch.rand(2, 6, 1, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    res = cem_plan(cost, 2, 1, 2, samples=4, iterations=0, elites=2, prior=prior)
    assert calls == [6]  # the proposals are scored once, nothing else
    best = cost(prior).argmin(dim=1)
    torch.testing.assert_close(res.best_actions, prior[torch.arange(2), best])
    torch.testing.assert_close(res.best_cost, cost(prior).min(dim=1).values)
    assert res.iteration_costs.shape == (2, 0)
    with pytest.raises(ValueError, match="iterations=0 .* no prior: expected >= 1, or 0 with a prior"):
        cem_plan(cost, 2, 1, 2, iterations=0)
    with pytest.raises(ValueError, match="iterations=0 with pick='mean'"):
        cem_plan(cost, 2, 1, 2, iterations=0, pick="mean", prior=prior)
    with pytest.raises(ValueError, match=r"policy.cem_iterations=0 \(cem_prior=False"):
        tiny_config(cem_iterations=0, cem_prior=False)


def test_prior_windows_come_from_the_train_split_and_travel_in_the_checkpoint(tiny_grip_dataset, tmp_path):
    import pandas as pd
    from lerobot.datasets import LeRobotDatasetMetadata

    from policies.deform_wm.action_prior import grip_windows

    root, repo_id = tiny_grip_dataset  # 4 episodes of 2 grips, train 0:3
    df = pd.concat(pd.read_parquet(f) for f in sorted((root / "data").glob("*/*.parquet")))
    grips = {e: np.stack(g.sort_values("frame_index")["action"].to_numpy())[:-1] for e, g in df.groupby("episode_index")}
    np.testing.assert_allclose(grip_windows(root, None, 2), [grips[e] for e in range(3)])  # 1 window per episode
    np.testing.assert_allclose(grip_windows(root, [3], 1), grips[3][:, None])  # 2 one-grip windows
    with pytest.raises(ValueError, match="no episode has 3 grips"):
        grip_windows(root, None, 3)

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    built = DeformWMPolicy(tiny_config(cem_prior=True), dataset_meta=meta)
    np.testing.assert_allclose(built.config.cem_prior_actions, grip_windows(root, None, 2))
    built.save_pretrained(tmp_path)
    loaded = DeformWMPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.cem_prior and loaded.config.cem_prior_actions == built.config.cem_prior_actions
    img = np.random.default_rng(0).integers(0, 255, size=(2, 224, 224, 3), dtype=np.uint8)
    for horizon in (2, 1):  # MPC's later replans propose the windows' last grips
        actions, _ = loaded.plan(img, img[::-1], horizon=horizon)
        assert actions.shape == (2, horizon, 4)
    with pytest.raises(ValueError, match="holds 2-grip sequences"):
        loaded.plan(img, img, horizon=3)
    loaded.config.cem_iterations = 0  # the plan is a training window, exactly (in dataset units)
    actions, _ = loaded.plan(img, img[::-1])
    windows = np.asarray(built.config.cem_prior_actions, np.float32)
    for a in actions:
        assert np.abs(windows - np.asarray(a)).max(axis=(1, 2)).min() < 1e-5
    with pytest.raises(ValueError, match="cem_prior_actions is empty"):
        DeformWMPolicy(tiny_config(cem_prior=True)).plan(img, img)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return DeformWMPolicy(tiny_config(seed=0)).eval()


def test_plan_api_units_bounds_and_batching(policy):
    cur = np.random.default_rng(0).integers(0, 255, size=(3, 224, 224, 3), dtype=np.uint8)
    goal = np.random.default_rng(1).integers(0, 255, size=(3, 224, 224, 3), dtype=np.uint8)
    actions, info = policy.plan(cur, goal, horizon=3)
    assert actions.shape == (3, 3, 4) and actions.dtype == np.float32
    low, high = policy.action_low.numpy(), policy.action_high.numpy()
    assert (actions >= low - 1e-6).all() and (actions <= high + 1e-6).all()
    assert info["cem_costs"].shape == (3, policy.config.cem_iterations) and info["final_cost"].shape == (3,)
    assert info["plan_time_s"] > 0
    # final_cost is the latent cost of the returned plan
    z_goal = policy.encode(goal)
    pred = policy.rollout(cur, actions)
    cost = policy.latent_cost(pred[:, -1], z_goal).numpy()
    np.testing.assert_allclose(info["final_cost"], cost, rtol=0.05, atol=1e-3)  # bf16 planning vs fp32 check


def test_microbatching_does_not_change_costs():
    torch.manual_seed(0)
    a = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False, plan_microbatch=1)).eval()
    b = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False, plan_microbatch=64)).eval()
    b.load_state_dict(a.state_dict())
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    pa, ia = a.plan(cur, goal)
    pb, ib = b.plan(cur, goal)
    np.testing.assert_allclose(ia["cem_costs"], ib["cem_costs"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(pa, pb, atol=1e-5)


@pytest.mark.parametrize("bf16", [False, True])
def test_cached_rollouts_plan_like_the_full_recompute(bf16):
    """The planner's key/value cache (dynamics.step) against recomputing every frame: the same
    predictions from a history of 1 and of 2 frames, and the same CEM costs and plan."""
    torch.manual_seed(0)
    cached = DeformWMPolicy(tiny_config(seed=5, plan_bf16=bf16, horizon=3, n_history=3)).eval()
    for dyn in cached.members:  # the zero-initialised delta head would predict "no change" either way
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    full = DeformWMPolicy(tiny_config(seed=5, plan_bf16=bf16, horizon=3, n_history=3, plan_kv_cache=False)).eval()
    full.load_state_dict(cached.state_dict())
    z = torch.randn(4, 2, cached.config.n_patches, cached.config.latent_dim)
    a = torch.rand(4, 3, 4) * 2 - 1
    tol = dict(rtol=0.05, atol=0.05) if bf16 else dict(rtol=1e-5, atol=1e-5)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        for hist, acts in ((z[:, :1], a), (z, a[:, :2])):  # h + T - 1 = n_history: the cache covers it
            got = cached._rollout_normalized(hist, a[:, :hist.shape[1] - 1], acts).float()
            want = full._rollout_normalized(hist, a[:, :hist.shape[1] - 1], acts).float()
            assert got.shape == (4, acts.shape[1], *z.shape[2:]) and not torch.equal(got[:, -1], hist[:, -1])
            torch.testing.assert_close(got, want, **tol)
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    (pa, ia), (pb, ib) = cached.plan(cur, goal), full.plan(cur, goal)
    np.testing.assert_allclose(ia["cem_costs"], ib["cem_costs"], rtol=0.02 if bf16 else 1e-4, atol=1e-5)
    if not bf16:  # bf16 rounding may swap two near-equal elites; the costs above bound the difference
        np.testing.assert_allclose(pa, pb, atol=1e-5)


def test_checkpoints_without_temporal_anchor_load_last_anchored(tmp_path):
    policy = DeformWMPolicy(tiny_config())
    policy.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg.pop("temporal_anchor") == "first"
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    old = DeformWMPolicy.from_pretrained(tmp_path)
    assert old.config.temporal_anchor == "last" and not old.dynamics.first_anchored


def test_checkpoints_from_before_the_prior_load_without_it(tmp_path):
    policy = DeformWMPolicy(tiny_config(cem_prior=True, cem_prior_actions=[[[0.0, 0.0, 0.05, 0.0]] * 2] * 3))
    policy.save_pretrained(tmp_path)
    assert DeformWMPolicy.from_pretrained(tmp_path).config.cem_prior  # saved with the prior: loads with it
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["cem_prior"], cfg["cem_prior_actions"]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    old = DeformWMPolicy.from_pretrained(tmp_path)
    assert not old.config.cem_prior and old.config.cem_prior_actions is None
    old.plan(np.zeros((1, 224, 224, 3), np.uint8), np.zeros((1, 224, 224, 3), np.uint8))  # plans as before


def test_new_policies_keep_every_elite_and_older_checkpoints_plan_classic_cem(tmp_path):
    policy = DeformWMPolicy(tiny_config(cem_prior=False))
    assert policy.config.cem_keep_elites is None and policy.config.kept_elites() == policy.config.cem_elites
    policy.save_pretrained(tmp_path)
    assert DeformWMPolicy.from_pretrained(tmp_path).config.kept_elites() == policy.config.cem_elites
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["cem_keep_elites"]  # saved before the field: it planned with classic CEM, and still does
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    assert DeformWMPolicy.from_pretrained(tmp_path).config.kept_elites() == 0


def test_new_policies_refine_by_gradient_and_older_checkpoints_do_not(tmp_path):
    policy = DeformWMPolicy(tiny_config(cem_prior=False))
    assert policy.config.cem_grad_steps == 20
    policy.save_pretrained(tmp_path)
    assert DeformWMPolicy.from_pretrained(tmp_path).config.cem_grad_steps == 20
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg["cem_grad_steps"]  # saved before the field: it executed CEM's plan as it was, and still does
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    assert DeformWMPolicy.from_pretrained(tmp_path).config.cem_grad_steps == 0


def test_select_action_and_plan_agree_from_a_fresh_episode(policy):
    """deform-eval plans with plan(), lerobot-eval with select_action (history, warm start): from the
    same state, a fresh episode, both must give the same grips."""
    rng = np.random.default_rng(2)
    cur, goal = (rng.integers(0, 255, size=(2, 224, 224, 3), dtype=np.uint8) for _ in range(2))
    actions, _ = policy.plan(cur, goal)

    def as_batch(images):  # what lerobot-eval hands the policy: float (B, 3, H, W) in [0, 1]
        return torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255

    batch = {"observation.images.top": as_batch(cur), "observation.images.goal": as_batch(goal)}
    policy.reset()
    torch.testing.assert_close(policy.predict_action_chunk(batch), torch.from_numpy(actions), rtol=0, atol=0)
    torch.testing.assert_close(policy.select_action(batch), torch.from_numpy(actions[:, 0]), rtol=0, atol=0)
    policy.reset()


def test_select_action_history_warm_start_and_reset(policy):
    policy.reset()
    batch = {"observation.images.top": torch.rand(2, 3, 224, 224), "observation.images.goal": torch.rand(2, 3, 224, 224)}
    with pytest.raises(KeyError, match="observation.images.goal"):
        policy.select_action({"observation.images.top": batch["observation.images.top"]})
    for step in range(4):
        action = policy.select_action(batch)
        assert action.shape == (2, 4)
        assert (action >= policy.action_low).all() and (action <= policy.action_high).all()
        assert len(policy._z_history) == min(step + 1, policy.config.n_history)
    assert policy._warm_mean is not None
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, policy.config.horizon, 4)
    policy.reset()
    assert policy._warm_mean is None and len(policy._z_history) == 0


def test_decoded_cost_is_the_mse_of_the_pooled_decoded_patches():
    """cem_cost_space=decoded: pooling the latents and then decoding equals decoding every patch
    (bias included) and then pooling the images, because the patch decoder is linear."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(cem_cost_space="decoded", cem_cost_pool=2)).eval()
    torch.nn.init.normal_(policy.patch_decoder.bias)
    cfg, side = policy.config, policy.config.patches_per_side
    z, z_goal = torch.randn(3, cfg.n_patches, cfg.latent_dim), torch.randn(1, cfg.n_patches, cfg.latent_dim)

    def decoded_pooled(x):  # (B, N, D) -> (B, windows, 3 p p)
        with torch.no_grad():
            img = policy.patch_decoder(x)
        grid = img.reshape(x.shape[0], side, side, -1).permute(0, 3, 1, 2)
        return F.avg_pool2d(grid, 2, ceil_mode=True).flatten(2).transpose(1, 2)

    want = (decoded_pooled(z) - decoded_pooled(z_goal)).pow(2).mean(dim=(1, 2))
    torch.testing.assert_close(policy.latent_cost(z, z_goal), want, rtol=1e-4, atol=1e-6)
    policy.config.cem_cost_space = "latent"
    assert not torch.allclose(policy.latent_cost(z, z_goal), want)
    policy.config.cem_cost_space = "decoded"
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    actions, info = policy.plan(cur, goal)  # the plan's cost is the decoded cost of its rollout
    cost = policy.latent_cost(policy.rollout(cur, actions)[:, -1], policy.encode(goal)).numpy()
    np.testing.assert_allclose(info["final_cost"], cost, rtol=0.05, atol=1e-3)


def test_cost_levels_average_the_mse_over_coarser_windows():
    """cem_cost_levels=L: the mean of the MSEs after averaging windows pool, 2 pool, ... patches,
    checked by hand on a 4 x 4 grid where the two latents differ in one patch only."""
    policy = DeformWMPolicy(tiny_config(cem_cost_pool=1, cem_cost_levels=3)).eval()
    cfg = policy.config
    assert cfg.patches_per_side == 4
    z, z_goal = torch.zeros(1, cfg.n_patches, cfg.latent_dim), torch.zeros(1, cfg.n_patches, cfg.latent_dim)
    z[0, 5] = 2.0  # one patch, every dimension 2 away from the goal
    n = cfg.n_patches
    # per patch: 4 / 16 patches; 2 x 2 windows: (2/4)^2 over 4 windows; 4 x 4: (2/16)^2 over 1 window
    per_level = [4 / n, (2 / 4) ** 2 / 4, (2 / 16) ** 2]
    assert policy.latent_cost(z, z_goal, levels=1).item() == pytest.approx(per_level[0])
    assert policy.latent_cost(z, z_goal).item() == pytest.approx(np.mean(per_level))
    assert policy.latent_cost(z, z_goal, pool=2, levels=2).item() == pytest.approx(np.mean(per_level[1:]))
    # a shift the finest level cannot tell from a larger one, the coarse levels can
    near, far = torch.zeros_like(z), torch.zeros_like(z)
    near[0, 1], far[0, 15] = 2.0, 2.0  # z_goal' has its patch at 0: 1 patch away vs 3 rows and columns away
    goal = torch.zeros_like(z)
    goal[0, 0] = 2.0
    fine = [policy.latent_cost(x, goal, levels=1).item() for x in (near, far)]
    pyramid = [policy.latent_cost(x, goal).item() for x in (near, far)]
    assert fine[0] == pytest.approx(fine[1]) and pyramid[0] < pyramid[1]


@pytest.mark.parametrize("kw, expected", [
    (dict(cem_cost_levels=0), r"policy.cem_cost_levels=0: expected >= 1"),
    (dict(cem_cost_pool=2, cem_cost_levels=3), r"coarsest window cem_cost_pool x 2\^\(levels-1\) = 8 <= 4"),
])
def test_cost_levels_errors_name_the_field(kw, expected):
    with pytest.raises(ValueError, match=expected):
        tiny_config(**kw)


@pytest.mark.parametrize("kw, expected", [
    (dict(cem_cost_space="pixels"), r"policy.cem_cost_space='pixels': expected one of \('latent', 'decoded'\)"),
    (dict(cem_cost_space="decoded", recon_weight=0.0), "needs the patch decoder .* recon_weight=0.0"),
])
def test_cost_space_errors_name_the_field(kw, expected):
    with pytest.raises(ValueError, match=expected):
        tiny_config(**kw)


def assert_same_plan_under_inference_mode(policy, cur, goal, plan):
    """As lerobot-eval steps a policy: plan() and the first select_action() grip give the same plan."""
    with torch.inference_mode():
        again, _ = policy.plan(cur, goal)
        policy.reset()
        first = policy.select_action({"observation.images.top": cur, "observation.images.goal": goal})
    np.testing.assert_allclose(again, plan, atol=1e-6)
    np.testing.assert_allclose(first.numpy(), plan[:, 0], atol=1e-6)


def test_sum_cost_scores_every_predicted_frame():
    """cem_cost: "final" scores a candidate by its last predicted frame's latent cost, "sum" by the sum
    over all the horizon's frames (each step's own latent cost, as rollout predicts it)."""
    torch.manual_seed(0)
    final = DeformWMPolicy(tiny_config(plan_bf16=False)).eval()
    for dyn in final.members:  # the zero-initialised delta head would predict "no change" whatever the grips
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    summed = DeformWMPolicy(tiny_config(plan_bf16=False, cem_cost="sum")).eval()
    summed.load_state_dict(final.state_dict())
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    z0, zg, horizon = final.encode(cur), final.encode(goal), final.config.horizon
    assert horizon > 1
    candidates = 2 * torch.rand(2, 5, horizon, 4) - 1  # normalised grips, (B, S, T, A)
    with torch.no_grad():
        costs = [p.planning_cost(z0[:, None], z0.new_zeros(2, 0, 4), zg, horizon)(candidates) for p in (final, summed)]
        preds = torch.stack([final._rollout_normalized(z0[:, None], z0.new_zeros(2, 0, 4), candidates[:, s])
                             for s in range(5)], dim=1)  # (B, S, T, N, D)
        per_step = final.latent_cost(preds, zg[:, None, None])  # (B, S, T)
    np.testing.assert_allclose(costs[0].numpy(), per_step[..., -1].numpy(), rtol=1e-5)
    np.testing.assert_allclose(costs[1].numpy(), per_step.sum(-1).numpy(), rtol=1e-5)
    assert (costs[1] > costs[0]).all()
    with pytest.raises(ValueError, match=r"policy.cem_cost='mean': expected one of \('final', 'sum'\)"):
        tiny_config(cem_cost="mean")


def test_gradient_steps_lower_the_plans_cost_and_report_the_cost_they_reach():
    """cem_grad_steps refines CEM's plan down the rollout's gradient: the same CEM search, a plan in the
    action box whose model cost is lower (never higher) than CEM's, and final_cost its actual cost."""
    torch.manual_seed(0)
    cem = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False, cem_iterations=3, cem_grad_steps=0)).eval()
    for dyn in cem.members:  # the zero-initialised delta head would predict "no change" whatever the grips
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    refined = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False, cem_iterations=3, cem_grad_steps=15,
                                         cem_grad_lr=0.05)).eval()
    refined.load_state_dict(cem.state_dict())
    cur, goal = torch.rand(3, 3, 224, 224), torch.rand(3, 3, 224, 224)
    (pa, ia), (pb, ib) = cem.plan(cur, goal), refined.plan(cur, goal)
    np.testing.assert_allclose(ia["cem_costs"], ib["cem_costs"], rtol=1e-5)  # one search before the descent
    assert (ib["final_cost"] <= ia["final_cost"] + 1e-7).all() and (ib["final_cost"] < 0.99 * ia["final_cost"]).any()
    low, high = refined.action_low.numpy(), refined.action_high.numpy()
    assert (pb >= low - 1e-6).all() and (pb <= high + 1e-6).all() and not np.allclose(pa, pb)
    cost = refined.latent_cost(refined.rollout(cur, pb)[:, -1], refined.encode(goal)).numpy()
    np.testing.assert_allclose(ib["final_cost"], cost, rtol=1e-4, atol=1e-7)
    assert_same_plan_under_inference_mode(refined, cur, goal, pb)
    with pytest.raises(ValueError, match=r"policy.cem_grad_steps=-1, policy.cem_grad_lr=0.02: expected steps >= 0"):
        tiny_config(cem_grad_steps=-1)


def test_progress_bars_count_cem_iterations_and_gradient_steps_and_change_no_plan(capsys):
    """A batched plan takes minutes (deform-eval's open loop, deform-collect): plan(progress=...) shows
    CEM's iterations and the gradient steps as tqdm bars, with the same plan as without them."""
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False, cem_iterations=3, cem_grad_steps=4)).eval()
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    quiet, _ = policy.plan(cur, goal)
    assert "planning" not in capsys.readouterr().err
    shown, _ = policy.plan(cur, goal, progress="planning 2 goals")
    err = capsys.readouterr().err
    assert "planning 2 goals:   0%" in err and "0/3 [" in err, err  # leave=False: the bars clear when done
    assert "planning 2 goals: gradient steps:   0%" in err and "0/4 [" in err, err
    np.testing.assert_array_equal(quiet, shown)


def test_gradient_starts_refine_each_elite_on_its_own_and_execute_the_lowest():
    """cem_grad_starts = 4: CEM's plan and its next 3 last elites descend independently (each as it would
    alone), the lowest-cost result is executed, and its cost is never above one start's."""
    torch.manual_seed(0)
    search = dict(seed=3, plan_bf16=False, cem_samples=8, cem_elites=4, cem_iterations=3, cem_grad_steps=8,
                  cem_grad_lr=0.05)
    one = DeformWMPolicy(tiny_config(**search)).eval()
    for dyn in one.members:
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    four = DeformWMPolicy(tiny_config(**search, cem_grad_starts=4)).eval()
    four.load_state_dict(one.state_dict())
    cur, goal = torch.rand(3, 3, 224, 224), torch.rand(3, 3, 224, 224)
    (pa, ia), (pb, ib) = one.plan(cur, goal), four.plan(cur, goal)
    np.testing.assert_allclose(ia["cem_costs"], ib["cem_costs"], rtol=1e-5)  # one search
    assert (ib["final_cost"] <= ia["final_cost"] * (1 + 1e-5)).all() and (ib["final_cost"] < 0.99 * ia["final_cost"]).any()
    cost = four.latent_cost(four.rollout(cur, pb)[:, -1], four.encode(goal)).numpy()
    np.testing.assert_allclose(ib["final_cost"], cost, rtol=1e-4, atol=1e-7)
    assert_same_plan_under_inference_mode(four, cur, goal, pb)

    z0, zg, horizon = four.encode(cur), four.encode(goal), four.config.horizon
    cost_fn = four.planning_cost(z0[:, None], z0.new_zeros(3, 0, 4), zg, horizon)
    with torch.no_grad():
        res = four.run_cem(cost_fn, 3, horizon)
        starts, costs = four.gradient_starts(res)
        assert starts.shape == (3, 4, horizon, 4) and torch.equal(starts[:, 0], res.best_actions)
        np.testing.assert_allclose(costs.numpy(), cost_fn(starts).numpy(), rtol=1e-5)
    plan, best = four.refine_by_gradient(cost_fn, starts, costs)
    alone = [four.refine_by_gradient(cost_fn, starts[:, k : k + 1], costs[:, k : k + 1]) for k in range(4)]
    alone_cost = torch.stack([c for _, c in alone], dim=1)  # (B, 4)
    np.testing.assert_allclose(best.numpy(), alone_cost.min(dim=1).values.numpy(), rtol=1e-4)
    pick = alone_cost.argmin(dim=1)
    for b in range(3):
        np.testing.assert_allclose(plan[b].numpy(), alone[int(pick[b])][0][b].numpy(), atol=1e-4)
    with pytest.raises(ValueError, match=r"policy.cem_grad_starts=5: expected 1..cem_elites=4"):
        tiny_config(**search, cem_grad_starts=5)


def test_robust_gradient_steps_choose_by_the_smoothed_cost_and_report_the_plain_one():
    """cem_grad_noise: the steps descend, and the plan is chosen by, the mean cost over fixed perturbations
    of the grips (never above that of CEM's plan); final_cost is the executed plan's own cost; the same
    plan again and under inference mode; at a vanishing noise the smoothed cost is the plain one."""
    torch.manual_seed(0)
    search = dict(seed=3, plan_bf16=False, cem_iterations=3, cem_grad_steps=10, cem_grad_lr=0.05)
    plain = DeformWMPolicy(tiny_config(**search)).eval()
    for dyn in plain.members:
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    robust = DeformWMPolicy(tiny_config(**search, cem_grad_noise=0.2, cem_grad_draws=3)).eval()
    robust.load_state_dict(plain.state_dict())
    cur, goal = torch.rand(3, 3, 224, 224), torch.rand(3, 3, 224, 224)
    (pa, ia), (pb, ib) = plain.plan(cur, goal), robust.plan(cur, goal)
    np.testing.assert_allclose(ia["cem_costs"], ib["cem_costs"], rtol=1e-5)  # one search before the descent
    assert not np.allclose(pa, pb)
    cost = robust.latent_cost(robust.rollout(cur, pb)[:, -1], robust.encode(goal)).numpy()
    np.testing.assert_allclose(ib["final_cost"], cost, rtol=1e-4, atol=1e-7)

    z0, zg, horizon = robust.encode(cur), robust.encode(goal), robust.config.horizon
    cost_fn = robust.planning_cost(z0[:, None], z0.new_zeros(3, 0, 4), zg, horizon)
    with torch.no_grad():
        res = robust.run_cem(cost_fn, 3, horizon)
        smoothed = robust.robust_cost(cost_fn, res.best_actions[:, None].shape)
        chosen = robust.normalize_actions(torch.as_tensor(pb))[:, None]
        assert (smoothed(chosen) <= smoothed(res.best_actions[:, None]) * (1 + 1e-5)).all()
        assert (smoothed(chosen) < 0.99 * smoothed(res.best_actions[:, None])).any()
        robust.config.cem_grad_noise = 1e-6
        tiny = robust.robust_cost(cost_fn, chosen.shape)(chosen)
        robust.config.cem_grad_noise = 0.2
        np.testing.assert_allclose(tiny.numpy(), cost_fn(chosen).numpy(), rtol=1e-4)
    assert_same_plan_under_inference_mode(robust, cur, goal, pb)
    for kw in ({"cem_grad_noise": -0.1}, {"cem_grad_noise": float("nan")}, {"cem_grad_draws": 0}):
        with pytest.raises(ValueError, match=r"policy.cem_grad_noise=.*policy.cem_grad_draws=.*expected a finite"):
            tiny_config(**kw)


def _untrained_pair(seed_b: int):
    """Two tiny policies whose dynamics predict change (the zero-initialised delta head would not)."""
    torch.manual_seed(0)
    a = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False)).eval()
    for dyn in a.members:
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    torch.manual_seed(seed_b)
    b = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False)).eval()
    for dyn in b.members:
        torch.nn.init.normal_(dyn.head.weight, std=0.2)
    return a, b


def test_joint_plan_of_one_model_twice_is_its_own_plan():
    """Dividing by the start state's cost rescales each problem's costs, so CEM ranks, samples and
    plans exactly as the single model does; the reported cost is relative to the start's."""
    from policies.deform_wm.joint_plan import plan_jointly

    a, _ = _untrained_pair(1)
    twin = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False)).eval()
    twin.load_state_dict(a.state_dict())
    cur, goal = torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224)
    start = a.latent_cost(a.encode(cur), a.encode(goal)).numpy()
    plans = []
    for steps, tol in ((0, 1e-6), (5, 1e-4)):  # Adam's steps do not depend on the gradient's scale either
        a.config.cem_grad_steps = twin.config.cem_grad_steps = steps
        with torch.inference_mode():  # as lerobot-eval would call it
            (single, info), (joint, jinfo) = a.plan(cur, goal), plan_jointly([a, twin], cur, goal)
        np.testing.assert_allclose(joint, single, atol=tol)
        np.testing.assert_allclose(jinfo["final_cost"], info["final_cost"] / start, rtol=10 * tol)
        plans.append(single)
    assert not np.allclose(*plans)  # the gradient steps moved the plan


def test_joint_plan_cost_is_the_members_mean_relative_cost():
    from policies.deform_wm.joint_plan import plan_jointly

    a, b = _untrained_pair(7)
    cur, goal = torch.rand(3, 3, 224, 224), torch.rand(3, 3, 224, 224)
    actions, info = plan_jointly([a, b], cur, goal, horizon=2)
    assert actions.shape == (3, 2, 4) and info["cem_costs"].shape == (3, a.config.cem_iterations)
    rel = [(p.latent_cost(p.rollout(cur, actions)[:, -1], p.encode(goal))
            / p.latent_cost(p.encode(cur), p.encode(goal))).numpy() for p in (a, b)]
    np.testing.assert_allclose(info["final_cost"], (rel[0] + rel[1]) / 2, rtol=1e-4)
    assert not np.allclose(rel[0], rel[1], rtol=1e-3)  # the two models disagree: both terms count


def test_joint_plan_refuses_members_of_other_action_ranges():
    from policies.deform_wm.joint_plan import plan_jointly

    a, b = _untrained_pair(7)
    cur = torch.rand(1, 3, 224, 224)
    with pytest.raises(ValueError, match="at least 2 policies"):
        plan_jointly([a], cur, cur)
    b.action_high.mul_(2)
    with pytest.raises(ValueError, match="policy 1 has action_high=.*one dataset's action range"):
        plan_jointly([a, b], cur, cur)


def test_replans_see_the_frames_and_grips_so_far_and_start_from_the_given_grips():
    """deform-eval's --mpc_history / --mpc_warm_start: plan() rolls out from the last n_history frames
    observed with the grips between them (as the model was trained), and init_actions is CEM's start."""
    from policies.deform_wm.joint_plan import plan_jointly

    pol, _ = _untrained_pair(1)
    rng = np.random.default_rng(3)
    cur, goal = (rng.integers(0, 255, size=(2, 224, 224, 3), dtype=np.uint8) for _ in range(2))
    past = rng.integers(0, 255, size=(2, 3, 224, 224, 3), dtype=np.uint8)  # one frame more than the model sees
    low, high = pol.action_low.numpy(), pol.action_high.numpy()
    grips = (low + (high - low) * rng.random((2, 3, 4))).astype(np.float32)
    actions, info = pol.plan(cur, goal, 1, history_images=past, history_actions=grips)
    seen = np.concatenate([past[:, 1:], cur[:, None]], axis=1)  # n_history = 3 frames, the current one last
    z_hist = pol.encode(seen.reshape(-1, 224, 224, 3)).reshape(2, 3, *pol.encode(cur).shape[1:])
    z_goal = pol.encode(goal)
    cost = pol.latent_cost(pol.rollout(z_hist, actions, history_actions=grips[:, 1:])[:, -1], z_goal).numpy()
    np.testing.assert_allclose(info["final_cost"], cost, rtol=1e-4)
    alone = pol.latent_cost(pol.rollout(cur, actions)[:, -1], z_goal).numpy()
    assert np.abs(alone / cost - 1).min() > 1e-3  # the history changes the prediction of the same grips
    again, _ = pol.plan(cur, goal, 1, history_images=past[:, 1:], history_actions=grips[:, 1:])
    np.testing.assert_array_equal(again, actions)  # frames beyond n_history are not seen
    twin = DeformWMPolicy(tiny_config(seed=3, plan_bf16=False)).eval()
    twin.load_state_dict(pol.state_dict())
    pol.config.cem_grad_steps = twin.config.cem_grad_steps = 0  # CEM ranks alike on the relative cost
    single, _ = pol.plan(cur, goal, 1, history_images=past, history_actions=grips)
    joint, _ = plan_jointly([pol, twin], cur, goal, 1, history_images=past, history_actions=grips)
    np.testing.assert_allclose(joint, single, atol=1e-6)

    one = DeformWMPolicy(tiny_config(seed=3, cem_samples=1, cem_elites=1, cem_iterations=1, cem_grad_steps=0)).eval()
    planned, _ = one.plan(cur, goal, 2, init_actions=grips[:, 1:])  # one sample, the mean: the given grips
    np.testing.assert_allclose(planned, grips[:, 1:], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match=r"init_actions of shape \(2, 3, 4\): expected \(2, 2, 4\)"):
        one.plan(cur, goal, 2, init_actions=grips)
    with pytest.raises(ValueError, match="history_images and history_actions go together"):
        pol.plan(cur, goal, 1, history_images=past)
    with pytest.raises(ValueError, match=r"history_actions of shape \(2, 2, 4\).*one grip after each frame"):
        pol.plan(cur, goal, 1, history_images=past, history_actions=grips[:, 1:])
