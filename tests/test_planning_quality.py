"""Planning-quality levers of the world model: the multi-step (open-loop) loss against a
hand-computed case, the training noise on fed-back inputs, the ensemble's disagreement cost and the
uncertainty head's expected-error cost."""

import pytest
import torch

from tests.wm_fixtures import tiny_config, tiny_grip_dataset, tiny_real_export  # noqa: F401  (fixtures)

from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

torch.set_num_threads(2)


def _batch(policy, b=2, pad_first=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = policy.config.n_history
    frames = torch.rand(b, h + 1, 3, 224, 224, generator=g)
    actions = torch.rand(b, h, 4, generator=g) * (policy.action_high - policy.action_low) + policy.action_low
    batch = {policy.config.image_key: frames, "action": actions}
    if pad_first is not None:
        pad = torch.zeros(b, h + 1, dtype=torch.bool)
        pad[pad_first, 0] = True
        batch[f"{policy.config.image_key}_is_pad"] = pad
    return batch


@pytest.mark.parametrize("pad_first", [None, 0])
def test_multistep_loss_matches_a_hand_rolled_open_loop(pad_first):
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(multistep_weight=0.5, train_bf16=False, recon_weight=0.0,
                                        predict_delta=False)).eval()
    batch = _batch(policy, pad_first=pad_first)
    loss, info = policy.forward(batch)

    frames, a = batch[policy.config.image_key], policy.normalize_actions(batch["action"])
    with torch.no_grad():
        z = policy.encoder(frames.flatten(0, 1)).reshape(2, 4, policy.config.n_patches, -1)
        junk = torch.randn_like(z[:, :3]) * 10  # frames after position i must not change output i
        errs, tf_errs = [], []
        for s in range(2):
            start = 1 if (pad_first == s) else 0
            zs = junk[s : s + 1].clone()
            zs[:, start] = z[s, start]
            valid = torch.ones(1, 3, dtype=torch.bool)
            valid[:, :start] = False
            for i in range(start, 3):
                pred = policy.predict_next(zs, a[s : s + 1], valid)[:, i]
                errs.append((pred - z[s, i + 1]).pow(2).mean())
                if i + 1 < 3:
                    zs[:, i + 1] = pred
                tf_in = junk[s : s + 1].clone()
                tf_in[:, : i + 1] = z[s : s + 1, : i + 1]
                tf_errs.append((policy.predict_next(tf_in, a[s : s + 1], valid)[:, i] - z[s, i + 1]).pow(2).mean())
    open_mse, tf_mse = torch.stack(errs).mean().item(), torch.stack(tf_errs).mean().item()
    assert info["open_loop_mse"] == pytest.approx(open_mse, rel=1e-4)
    assert info["mse"] == pytest.approx(tf_mse, rel=1e-4)
    assert loss.item() == pytest.approx(tf_mse + 0.5 * open_mse, rel=1e-4)
    assert open_mse != pytest.approx(tf_mse, rel=1e-3)  # the open loop really fed back predictions


def test_multistep_loss_trains_and_is_off_by_default():
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(multistep_weight=1.0))
    loss, info = policy.forward(_batch(policy))
    loss.backward()
    assert "open_loop_mse" in info
    assert all(p.grad is not None for p in policy.dynamics.blocks.parameters())
    _, info0 = DeformWMPolicy(tiny_config()).forward(_batch(policy))
    assert "open_loop_mse" not in info0


@pytest.mark.parametrize("padded, counted", [([2, 3], "position 0"), ([0, 3], "position 1")])
def test_input_noise_spares_the_first_real_frame(padded, counted):
    """dynamics_input_noise: noise on the inputs after each window's first real frame, in training
    only. With the frames `padded` the loss counts one prediction (`counted`), which frame-causal
    attention makes depend on the first real frame alone: the noise must not change it."""
    torch.manual_seed(0)
    noisy = DeformWMPolicy(tiny_config(dynamics_input_noise=1.0, train_bf16=False)).train()
    clean = DeformWMPolicy(tiny_config(train_bf16=False)).train()
    clean.load_state_dict(noisy.state_dict())
    batch = _batch(noisy)
    pad = torch.zeros(2, noisy.config.n_history + 1, dtype=torch.bool)
    pad[:, padded] = True
    one_pair = {**batch, f"{noisy.config.image_key}_is_pad": pad}
    assert noisy.forward(one_pair)[1]["mse"] == pytest.approx(clean.forward(one_pair)[1]["mse"], rel=1e-6)
    assert noisy.forward(batch)[1]["mse"] != pytest.approx(clean.forward(batch)[1]["mse"], rel=1e-3)
    noisy.eval(), clean.eval()  # not at inference
    assert noisy.forward(batch)[1]["mse"] == pytest.approx(clean.forward(batch)[1]["mse"], rel=1e-6)
    with pytest.raises(ValueError, match=r"policy.dynamics_input_noise=-0.1: expected >= 0"):
        tiny_config(dynamics_input_noise=-0.1)


def test_ensemble_members_differ_and_disagreement_is_their_variance():
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(ensemble_size=3, predict_delta=False, cem_cost_pool=1)).eval()
    assert len(policy.members) == 3
    z = torch.randn(2, 1, policy.config.n_patches, policy.config.latent_dim)
    a = torch.zeros(2, 1, 4)
    preds = torch.stack([policy.predict_next(z, a, member=m)[:, -1] for m in range(3)])
    assert not torch.allclose(preds[0], preds[1])
    expected = preds.var(dim=0, unbiased=False).mean(dim=(-2, -1))
    torch.testing.assert_close(policy.disagreement(preds), expected)


def test_disagreement_penalty_steers_the_plan_away_from_where_members_differ():
    """With the penalty the chosen plan's members agree more than without it (same seed and goals)."""
    torch.manual_seed(0)
    cfg = dict(ensemble_size=3, predict_delta=False, cem_samples=16, cem_iterations=4, cem_elites=4, seed=0)
    policy = DeformWMPolicy(tiny_config(**cfg)).eval()
    imgs = (torch.rand(3, 3, 224, 224) * 255).to(torch.uint8)
    goals = (torch.rand(3, 3, 224, 224) * 255).to(torch.uint8)

    def spread(weight):
        policy.config.cem_disagreement_weight = weight
        actions, _ = policy.plan(imgs, goals)
        z0 = policy.encode(imgs)
        a = policy.normalize_actions(torch.as_tensor(actions))
        with torch.no_grad():
            preds = torch.stack([policy._rollout_normalized(z0[:, None], a[:, :0], a, m)[:, -1] for m in range(3)])
        return policy.disagreement(preds).mean().item()

    assert spread(100.0) < spread(0.0)


def test_uncertainty_head_is_a_passenger_of_the_mean_and_fits_alone(tmp_path):
    """The NLL leaves the mean model's gradients exactly as without the head; a checkpoint without a
    head refuses to plan with one and, with uncertainty_only, loads with only the head trainable."""
    torch.manual_seed(0)
    cfg = dict(train_bf16=False, predict_delta=True)
    with_head = DeformWMPolicy(tiny_config(uncertainty_head=True, **cfg))
    plain = DeformWMPolicy(tiny_config(**cfg))
    missing = plain.load_state_dict(with_head.state_dict(), strict=False)
    assert missing.unexpected_keys and all(".logvar_head." in k for k in missing.unexpected_keys)
    batch = _batch(plain)
    loss_a, info = with_head.forward(batch)
    loss_b, _ = plain.forward(batch)
    assert {"uncertainty_nll", "predicted_mse"} <= info.keys() and loss_a.item() != loss_b.item()
    loss_a.backward()
    loss_b.backward()
    params_a = dict(with_head.named_parameters())
    for name, p in plain.named_parameters():
        torch.testing.assert_close(params_a[name].grad, p.grad, msg=name)
    assert params_a["dynamics.logvar_head.2.bias"].grad.abs().sum() > 0

    plain.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="no uncertainty head: fit one first"):
        DeformWMPolicy.from_pretrained(tmp_path, config=tiny_config(uncertainty_head=True, **cfg))
    fitting = DeformWMPolicy.from_pretrained(tmp_path, config=tiny_config(uncertainty_head=True,
                                                                          uncertainty_only=True, **cfg))
    trainable = {n for n, p in fitting.named_parameters() if p.requires_grad}
    assert trainable and all(".logvar_head." in n for n in trainable)
    torch.testing.assert_close(fitting.dynamics.head.weight, plain.dynamics.head.weight)
    fitting.save_pretrained(tmp_path / "fitted")  # saved whole: a later fine-tune trains everything
    refit = DeformWMPolicy.from_pretrained(tmp_path / "fitted")
    assert refit.config.uncertainty_head and not refit.config.uncertainty_only and fitting.config.uncertainty_only
    assert all(p.requires_grad for p in refit.parameters())
    with pytest.raises(ValueError, match="cem_uncertainty_weight needs policy.uncertainty_head"):
        tiny_config(cem_uncertainty_weight=1.0)


def test_uncertainty_cost_adds_the_predicted_variance_summed_over_the_steps():
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(uncertainty_head=True, cem_cost_pool=1)).eval()
    with torch.no_grad():  # a variance that depends on the input, so the steps differ
        policy.dynamics.logvar_head[2].weight.normal_(0, 0.5)
    n, d = policy.config.n_patches, policy.config.latent_dim
    z_hist, a_hist = torch.randn(2, 1, n, d), torch.zeros(2, 0, 4)
    z_goal = torch.randn(2, n, d)
    cands = torch.rand(2, 5, 3, 4) * 2 - 1
    cost_fn = policy.planning_cost(z_hist, a_hist, z_goal, 3)
    base = cost_fn(cands)
    policy.config.cem_uncertainty_weight = 0.5
    penalised = policy.planning_cost(z_hist, a_hist, z_goal, 3)(cands)
    with torch.no_grad():
        flat = cands.reshape(10, 3, 4)
        idx = torch.arange(10) // 5
        preds, logvar = policy._rollout_normalized(z_hist[idx], a_hist[idx], flat, 0, True)
    expected = (preds[:, -1] - z_goal[idx]).pow(2).mean(dim=(-2, -1)) + 0.5 * logvar.exp().mean(dim=(-2, -1)).sum(1)
    # float32 summed in another order (micro-batches, AVX512 kernels): 1e-5 of costs of about 2
    close = {"atol": 1e-5, "rtol": 1e-4}
    torch.testing.assert_close(base, (preds[:, -1] - z_goal[idx]).pow(2).mean(dim=(-2, -1)).reshape(2, 5), **close)
    torch.testing.assert_close(penalised, expected.reshape(2, 5), **close)
    policy.config.plan_kv_cache = False  # the full recompute gives the same variances
    with torch.no_grad():
        _, logvar_full = policy._rollout_normalized(z_hist[idx], a_hist[idx], flat, 0, True)
    torch.testing.assert_close(logvar_full, logvar, atol=1e-5, rtol=1e-4)
    policy.config.cem_cost_pool = 2  # a 2 x 2 window's average: a quarter of its patches' variance
    torch.testing.assert_close(policy.variance_cost(logvar), logvar.exp().mean(dim=(-2, -1)) / 4)


def test_oracle_lands_far_closer_than_noop_and_reports_the_executed_cost():
    import numpy as np

    from deform_dataset.config import SimConfig
    from deform_dataset.sim import PlasticineSim
    from eval.goals import goal_suite, make_goal_set
    from eval.metrics import chamfer_both
    from eval.oracle import OracleArgs, oracle_plan, oracle_sim
    from eval.rollout import clip_to_workspace

    sim_cfg = SimConfig(n_particles=800, grid_size=32)  # one Taichi setting per process: the default
    sim = PlasticineSim(sim_cfg)
    args = OracleArgs(samples=12, iterations=3, elites=3, scenes=5)  # batches of 5, 5 and 2 candidates
    search = oracle_sim(sim_cfg, sim.grip_cfg, sim.renderer.cfg, args)
    assert search.scenes == 5
    suite = goal_suite("in_horizon", horizon=1)
    goals = make_goal_set(sim, sim_cfg, sim.grip_cfg, sim.renderer.cfg, 1, suite.min_grips, suite.max_grips,
                          suite.seed_base)
    goal = goals.goals[0].particles
    sim.reset()
    start = sim.snapshot()
    noop = chamfer_both(sim.particles(), goal)["chamfer_l2"]
    out = oracle_plan(search, start, goal, 1, args)
    assert out["grips_simulated"] == 12 * 3
    assert out["cost"] < 0.7 * noop  # measured 0.58 x no-op (16 x 4: 0.56; 8 x 4: 0.76, too few samples)
    sim.restore(start)  # executed alone, in a one-scene simulator: exactly what the batch measured
    for a in out["actions"]:
        sim.grip(clip_to_workspace(a, sim.grip_cfg))
    executed = chamfer_both(sim.particles(), goal)["chamfer_l2"]
    assert np.float32(executed) == np.float32(out["cost"])  # the planner keeps costs in float32
    assert np.all(np.diff(out["cem_costs"]) <= 1e-12)  # the best cost never gets worse
    assert out["prior_cost"] is None

    batches = []  # a batch_cost (benchmarks/oracle_bound.py --latent_cost) scores each batch's scenes in place

    def chamfer_in_place(s, n):
        batches.append(n)
        return [chamfer_both(s.particles(k), goal)["chamfer_l2"] for k in range(n)]

    again = oracle_plan(search, start, goal, 1, args, batch_cost=chamfer_in_place)
    assert batches == [5, 5, 2] * 3
    np.testing.assert_array_equal(again["actions"], out["actions"])
    assert again["cost"] == out["cost"]

    # --oracle.prior: proposals scored first (here the goal's own grip and the plan above), CEM from their elites
    truth = goals.goals[0].actions.astype(np.float64)
    primed = oracle_plan(search, start, goal, 1, args, prior=np.stack([out["actions"], truth]))
    assert primed["grips_simulated"] == 12 * 3 + 2
    assert primed["cost"] < 0.01 * noop  # the goal's own grip lands on the goal (up to float32 round trips)
    assert primed["prior_cost"] < 0.01 * noop and primed["cost"] <= primed["prior_cost"]  # the truth was a proposal
    with pytest.raises(ValueError, match="prior window 1 grip 0: z=.* outside the search box"):
        oracle_plan(search, start, goal, 1, args, prior=np.stack([truth, truth + [0.0, 0.0, 1.0, 0.0]]))
    with pytest.raises(FileNotFoundError, match="--oracle.prior=.*nowhere: not a LeRobot dataset"):
        OracleArgs(prior="/nowhere").validate()


def test_collect_appends_executed_plans_as_lerobot_episodes_training_reads(tiny_real_export, tmp_path, capsys):
    import json

    import numpy as np
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    from eval.collect import CollectConfig, CollectDataset, CollectGoals, CollectPolicy, collect
    from eval.evaluate import PlanArgs

    root, repo_id = tiny_real_export
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config(cem_iterations=2), dataset_stats=meta.stats)
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    out = tmp_path / "r1"
    args = dict(output_root=str(out), policy=CollectPolicy(path=str(ckpt)), dataset=CollectDataset(root=str(root)),
                goals=CollectGoals(num=2, min_grips=2, max_grips=3))
    for bad, match in ((PlanArgs(grad_steps=-1), "--plan.grad_steps=-1"), (PlanArgs(seed=1), "--plan_seed"),
                       (PlanArgs(keep_elites=9), r"--plan.keep_elites=9: expected 0..elites=2")):
        with pytest.raises(ValueError, match=match):
            collect(CollectConfig(**args, plan=bad))
    assert not out.exists()  # refused before anything was written
    # deform-eval's planner flags: the plans collected are the ones an evaluation with them executes
    summary = collect(CollectConfig(**args, plan=PlanArgs(iterations=1, keep_elites=1, grad_steps=1)))
    assert "planning 2 goals in one CEM call (8 samples x 1 iterations, 1 gradient steps)" in capsys.readouterr().err
    info = json.loads((out / "meta" / "info.json").read_text())
    assert summary["collected"] == 2 and summary["episodes"] == 6
    assert info["total_episodes"] == 6 and info["splits"] == {"train": "0:3,4:6", "val": "3:4"}
    sim_meta = json.loads((out / "meta" / "deform_sim.json").read_text())
    assert sim_meta["interaction"]["train_grips"] == 3 * 2 + 2 * 2
    assert all(s >= 500_000 for s in sim_meta["collected"]["rounds"][0]["goal_seeds"])
    planner = sim_meta["collected"]["rounds"][0]["planner"]
    assert (planner["iterations"], planner["keep_elites"], planner["grad_steps"]) == (1, 1, 1)
    ds = LeRobotDataset("local/r1", root=out, delta_timestamps={"observation.images.top": [-1, 0, 1], "action": [-1, 0]})
    assert len(ds) == 6 * 3
    src = LeRobotDataset(repo_id, root=root)
    first = ds.hf_dataset.select(range(len(src)))  # the source's frames come first, unchanged
    np.testing.assert_array_equal(np.stack(first["action"]), np.stack(src.hf_dataset["action"]))
    with np.load(out / "particles" / "episode_000004.npz") as z:
        assert z["positions"].shape == (3, 1000, 3)
        np.testing.assert_allclose(z["actions"], np.stack(ds.hf_dataset.select(range(12, 14))["action"]))
    batch = torch.utils.data.default_collate([ds[i] for i in range(12, 15)])  # collected frames train
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    # in 2 simulation processes (goals and executed plans): the same episodes, bit for bit
    other = tmp_path / "r1w2"
    collect(CollectConfig(**{**args, "output_root": str(other)}, plan=PlanArgs(iterations=1, keep_elites=1, grad_steps=1),
                          workers=2))
    for k in (4, 5):
        with np.load(out / "particles" / f"episode_00000{k}.npz") as a, np.load(other / "particles" / f"episode_00000{k}.npz") as b:
            assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[f], b[f]) for f in a.files)
    np.testing.assert_array_equal(np.stack(LeRobotDataset("local/r1w2", root=other).hf_dataset["action"]),
                                  np.stack(ds.hf_dataset["action"]))


def test_goal_suites_grip_counts_and_disjoint_seeds():
    from eval.collect import CollectGoals
    from eval.evaluate import GoalsArgs
    from eval.goals import goal_suite

    ih, ood = goal_suite("in_horizon", 3), goal_suite("ood", 3)
    assert (ih.min_grips, ih.max_grips) == (3, 3) and (ood.min_grips, ood.max_grips) == (4, 6)
    assert goal_suite("in_horizon", 2).max_grips == 2  # the planner's horizon, whatever it is
    ranges = [range(0, 1000), range(CollectGoals().seed_base, ood.seed_base),  # training, collection
              range(ood.seed_base, ood.seed_base + 1_000_000), range(ih.seed_base, ih.seed_base + 1_000_000)]
    for i, a in enumerate(ranges):
        for b in ranges[i + 1:]:
            assert not set(a) & set(b)
    assert GoalsArgs(suite="in_horizon").resolved(3) == {"num": 15, "min_grips": 3, "max_grips": 3,
                                                          "seed_base": ih.seed_base, "suite": "in_horizon"}
    with pytest.raises(ValueError, match="--goals.suite=ood fixes the grips and seeds: drop --goals.min_grips"):
        GoalsArgs(suite="ood", min_grips=2).resolved(3)
    with pytest.raises(ValueError, match="expected one of"):
        goal_suite("easy", 3)


def test_deform_eval_both_suites_with_oracle_writes_paired_quality(tmp_path):
    import json

    from eval.evaluate import run_cli

    out = tmp_path / "both"
    by_suite = run_cli(["--goals.suite=both", "--goals.num=1", f"--output_dir={out}", "--plan.horizon=1",
                        "--random.draws=1", "--oracle.enabled=true", "--oracle.samples=4", "--oracle.iterations=1",
                        "--oracle.elites=2", "--sim.n_particles=500", "--sim.grid_size=32"])
    assert set(by_suite) == {"in_horizon", "ood"}
    ih = json.loads((out / "in_horizon" / "results.json").read_text())
    ood = json.loads((out / "ood" / "results.json").read_text())
    assert ih["goal_set"]["suite"] == "in_horizon" and ih["goal_set"]["num_grips"] == [1]
    assert ood["goal_set"]["suite"] == "ood" and 4 <= ood["goal_set"]["num_grips"][0] <= 6
    assert ih["goal_set"]["seeds"] != ood["goal_set"]["seeds"]
    oracle = ih["methods"]["oracle"]
    assert oracle["cem"]["samples"] == 4 and len(oracle["per_goal"][0]["actions"]) == 1
    assert len(oracle["per_goal"][0]["cem_costs"]) == 1 and oracle["per_goal"][0]["grips_simulated"] == 4
    assert oracle["mean"]["chamfer_l2"] < ih["methods"]["noop"]["mean"]["chamfer_l2"]  # 4 tries at 1 grip
    quality = (out / "quality.md").read_text()
    assert "### suite in_horizon" in quality and "### suite ood" in quality and "| oracle[4x1 elites 2] |" in quality
    assert "### suite in_horizon: per goal" in quality and (out / "quality.png").stat().st_size > 10_000
    # reuse the same goals: --goals.path names the earlier run's folder
    again = run_cli(["--goals.suite=both", f"--goals.path={out}", f"--output_dir={tmp_path / 'again'}",
                     "--plan.horizon=1", "--random.draws=1", "--baselines=true", "--sim.n_particles=500",
                     "--sim.grid_size=32"])
    assert again["in_horizon"]["goal_set"]["seeds"] == ih["goal_set"]["seeds"]
    assert again["in_horizon"]["methods"]["noop"]["mean"] == ih["methods"]["noop"]["mean"]


def test_plan_prior_for_a_checkpoint_reads_the_dataset_its_train_config_names(tiny_grip_dataset, tmp_path):
    import json

    import numpy as np

    from eval.evaluate import training_grip_windows
    from policies.deform_wm.action_prior import grip_windows

    root, _ = tiny_grip_dataset
    ckpt = tmp_path / "pretrained_model"
    ckpt.mkdir()
    with pytest.raises(ValueError, match="train_config.json does not name the training dataset"):
        training_grip_windows(ckpt, 2)
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"root": str(tmp_path / "moved"), "episodes": [0]}}))
    with pytest.raises(FileNotFoundError, match="moved"):
        training_grip_windows(ckpt, 2)
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"root": str(root), "episodes": [0, 2]}}))
    np.testing.assert_allclose(training_grip_windows(ckpt, 2), np.asarray(grip_windows(root, None, 2))[[0, 2]])
    # a checkpoint's own sequences are kept unless they are shorter than the plan (then the dataset's)
    from eval.evaluate import prior_windows

    one_grip = [[[0.0, 0.0, 0.05, 0.0]]]
    assert prior_windows(ckpt, one_grip, 1) is one_grip
    np.testing.assert_allclose(prior_windows(ckpt, one_grip, 2), training_grip_windows(ckpt, 2))
    (ckpt / "train_config.json").unlink()
    with pytest.raises(ValueError, match="stores no 2-grip policy.cem_prior_actions"):
        prior_windows(ckpt, one_grip, 2)


def test_prediction_accuracy_per_grip(tmp_path):
    """benchmarks/prediction_accuracy.py's per-grip sums: one count per val episode at each grip (--split train: the
    train split's episodes instead), the no-change cost
    of grip t is that of frame t-1 against frame t, and at grip 1 the one-step prediction is the open loop's (both
    from the real cube) while later ones are not (real history against fed-back predictions); the PNG is written."""
    import importlib.util
    from pathlib import Path

    import numpy as np

    from tests.wm_fixtures import write_synthetic_grip_dataset

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "prediction_accuracy.py"
    spec = importlib.util.spec_from_file_location("prediction_accuracy", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    root = write_synthetic_grip_dataset(tmp_path / "grips3", repo_id="local/grips3", episodes=3, val_episodes=2, grips=3)
    episodes = bench.episode_frames(root)
    assert [(len(images), len(actions)) for images, actions in episodes] == [(4, 3), (4, 3)]
    train = bench.episode_frames(root, split="train")  # episode 0 only: the splits are disjoint
    assert len(train) == 1 and not any(torch.equal(train[0][1], actions) for _, actions in episodes)
    chosen = bench.episode_frames(root, episodes="1:3")  # --episodes: any episodes, here the val split's
    assert len(chosen) == 2 and all(torch.equal(a, b) for (_, a), (_, b) in zip(chosen, episodes))
    for bad in ("2:4", "1-3"):
        with pytest.raises(ValueError, match="--episodes="):
            bench.episode_frames(root, episodes=bad)
    torch.manual_seed(0)
    policy = DeformWMPolicy(tiny_config()).eval()
    sums, counts = bench.grip_costs(policy, episodes)
    assert counts.tolist() == [2, 2, 2]
    with torch.no_grad():
        zs = [policy.encode(images) for images, _ in episodes]
    for k in bench.POOLS:
        copy = [sum(policy.latent_cost(z[t], z[t + 1], pool=k).item() for z in zs) for t in range(3)]
        np.testing.assert_allclose(sums[k][:, 0], copy, rtol=1e-5)
        assert sums[k][0, 1] == pytest.approx(sums[k][0, 2], rel=1e-5)
        assert not np.allclose(sums[k][1:, 1], sums[k][1:, 2], rtol=1e-3)
    bench.plot(tmp_path / "per_grip.png", {"tiny": sums[2][:, 1:] / sums[2][:, :1]}, root)
    assert (tmp_path / "per_grip.png").stat().st_size > 1000


def test_latent_cost_diagnostic_finds_the_runs_method():
    """benchmarks/latent_cost_diagnostic.py reads the method that planned with the run: "<method>@run" in an evaluation
    of several runs, the one deform_wm method of a single run's (with or without a --plan.label: session 50's
    labelled evaluations were refused before), and an ambiguous or missing one is an error naming the candidates."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "latent_cost_diagnostic.py"
    spec = importlib.util.spec_from_file_location("latent_cost_diagnostic", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    several = {"noop": {}, "deform_wm[learned]+k4@run_s0": {}, "deform_wm[learned]+k4@run_s1": {}}
    assert bench.method_for_run(several, "run_s1") == "deform_wm[learned]+k4@run_s1"
    for label in ("", "+prior50keep4gd20"):
        assert bench.method_for_run({"noop": {}, f"deform_wm[learned]{label}": {}}, "any") == f"deform_wm[learned]{label}"
    with pytest.raises(ValueError, match="0 methods for run run_s2"):
        bench.method_for_run(several, "run_s2")
    with pytest.raises(ValueError, match="2 methods for run x"):
        bench.method_for_run({"deform_wm[learned]": {}, "deform_wm[learned]+k4": {}}, "x")
