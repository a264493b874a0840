"""deform-eval end to end on a tiny simulator (1000 particles, 32^3 grid), 2 goals, an
untrained tiny checkpoint with CEM 4 x 2; and the clear errors on bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun_cli
from tests.eval_fixtures import TINY_SIM_FLAGS, make_tiny_checkpoint, shared_goal_set
from tests.wm_fixtures import tiny_grip_dataset  # noqa: F401 (fixture)

from eval.evaluate import run_cli as main

RERUN_BIN = Path(rerun_cli.__file__).parent / "rerun"
METHODS = ["deform_wm[learned]", "noop", "random", "replay"]


@pytest.fixture(scope="module")
def artefacts(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval_e2e")
    goals, _ = shared_goal_set(tmp_path_factory)
    ckpt = make_tiny_checkpoint(base / "run")
    (ckpt / "README.md").write_text("# tiny\n\n## Evaluation\n\n{{evaluation}}\n\n## Training\n\nkeep me\n")
    return base, goals, ckpt


@pytest.fixture(scope="module")
def open_loop(artefacts):
    base, goals, ckpt = artefacts
    out = base / "out"
    results = main([f"--policy.path={ckpt.parent}", f"--goals.path={goals}", f"--output_dir={out}",
                    "--random.draws=2", "--plan.horizon=1"])
    return out, results


def test_results_json(open_loop, artefacts):
    out, _ = open_loop
    r = json.loads((out / "results.json").read_text())
    assert list(r["methods"]) == METHODS
    # the simulator the checkpoint carries (its training data's), not the goal set's or the defaults
    assert r["config"]["sim"]["n_particles"] == 1000 and r["config"]["settings_source"].endswith("pretrained_model/deform_sim.json")
    assert r["goal_set"]["seeds"] == [1_000_000, 1_000_001] and r["goal_set"]["num_grips"] == [2, 2]
    for name, m in r["methods"].items():
        assert len(m["per_goal"]) == 2
        for key in ("chamfer_sq", "chamfer_l2", "image_mse"):
            assert m["mean"][key] == pytest.approx(np.mean([g[key] for g in m["per_goal"]]))
            assert m["std"][key] == pytest.approx(np.std([g[key] for g in m["per_goal"]]))
    wm, noop, rnd, replay = (r["methods"][n] for n in METHODS)
    assert replay["mean"]["chamfer_l2"] < 1e-9 and replay["mean"]["image_mse"] < 1e-12  # deterministic simulator
    assert noop["mean"]["chamfer_l2"] > 1e-3 and all(g["actions"] == [] for g in noop["per_goal"])
    assert all(len(g["draws"]) == 2 for g in rnd["per_goal"])
    assert rnd["per_goal"][0]["chamfer_l2"] == pytest.approx(np.mean([d["chamfer_l2"] for d in rnd["per_goal"][0]["draws"]]))
    assert all(len(g["actions"]) == 1 for g in wm["per_goal"])
    assert all(len(g["actions"]) == 2 for g in replay["per_goal"])  # the goal's own 2 grips
    assert wm["mean"]["plan_time_s"] > 0 and wm["mean"]["final_latent_cost"] is not None
    assert wm["cem"] == {"samples": 4, "iterations": 2, "elites": 2, "keep_elites": 2, "cost_pool": 2, "cost_levels": 1,
                         "cost_space": "latent", "horizon": 1, "prior": 0, "prior_digest": None, "init_std": 1.0,
                         "min_std": 0.05, "momentum": 0.0, "cost": "final", "pick": "best", "disagreement_weight": 0.0,
                         "uncertainty_weight": 0.0, "grad_steps": 20, "grad_lr": 0.02,
                         "bf16": wm["cem"]["bf16"]}  # every planner setting, for eval.quality
    # Nearest-neighbour distances are far below 1 m, so d^2 < d: the squared form is the smaller one.
    assert 0 < noop["mean"]["chamfer_sq"] < noop["mean"]["chamfer_l2"]


def test_report_files(open_loop):
    out, _ = open_loop
    md = (out / "results.md").read_text()
    for name in METHODS:
        assert f"| {name} |" in md
    assert "paper: learned embeddings" in md
    png = out / "results.png"
    assert png.stat().st_size > 20_000
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temp files left


def test_recording(open_loop):
    out, _ = open_loop
    rrd = out / "rollouts.rrd"
    assert subprocess.run([str(RERUN_BIN), "rrd", "verify", str(rrd)], capture_output=True, timeout=60).returncode == 0
    from rerun.experimental import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(rrd).stream()}
    for m in ("deform_wm_learned_", "noop", "random", "replay"):
        for k in range(2):
            assert f"/{m}/goal_{k}/camera" in paths and f"/{m}/goal_{k}/world/goal_particles" in paths
    assert "/deform_wm_learned_/goal_0/plan/grip_1/cem_cost" in paths
    assert "/deform_wm_learned_/goal_1/world/fingers" in paths


def test_model_card_section(open_loop, artefacts):
    _, _, ckpt = artefacts
    card = (ckpt / "README.md").read_text()
    assert "{{evaluation}}" not in card and "| deform_wm[learned] |" in card and "keep me" in card


def test_mpc(artefacts):
    base, goals, ckpt = artefacts
    out = base / "mpc"
    r = main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={out}", "--mpc=true",
              "--baselines=false", "--plan.horizon=2", "--update_cards=false"])
    assert list(r["methods"]) == ["deform_wm[learned]"] and r["config"]["mpc"] is True
    assert all(len(g["actions"]) == 2 for g in r["methods"]["deform_wm[learned]"]["per_goal"])
    from rerun.experimental import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(out / "rollouts.rrd").stream()}
    assert {"/deform_wm_learned_/goal_0/plan/grip_1/cem_cost", "/deform_wm_learned_/goal_0/plan/grip_2/cem_cost"} <= paths
    # MPC plans all goals in one CEM call per grip, as open loop does: its first plan, and so its first
    # grip, is open loop's own, and only the replans differ (the second grips; this tiny model's plans do)
    ol = main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'mpc_ol'}",
               "--baselines=false", "--plan.horizon=2", "--update_cards=false"])
    mpc_grips, ol_grips = ([g["actions"] for g in x["methods"]["deform_wm[learned]"]["per_goal"]] for x in (r, ol))
    assert [a[0] for a in mpc_grips] == [a[0] for a in ol_grips]
    assert [a[1] for a in mpc_grips] != [a[1] for a in ol_grips]


def test_mpc_with_the_history_and_the_previous_plan(artefacts, tmp_path):
    base, goals, ckpt = artefacts
    flags = [f"--policy.path={ckpt}", f"--goals.path={goals}", "--baselines=false", "--plan.horizon=2",
             "--update_cards=false", "--mpc_history=true", "--mpc_warm_start=true"]
    with pytest.raises(ValueError, match=r"--mpc_history=true changes MPC's replans, but --mpc=false"):
        main(flags + [f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()
    out = base / "mpc_history"
    r = main(flags + [f"--output_dir={out}", "--mpc=true"])
    assert r["config"] | {"mpc": True, "mpc_history": True, "mpc_warm_start": True} == r["config"]
    assert all(len(g["actions"]) == 2 for g in r["methods"]["deform_wm[learned]"]["per_goal"])
    assert "MPC (replan after every grip, from the frames and grips so far and the previous plan's" in (
        out / "results.md").read_text()


def test_mpc_grips_beyond_the_horizon(artefacts, tmp_path):
    base, goals, ckpt = artefacts
    flags = [f"--policy.path={ckpt}", f"--goals.path={goals}", "--baselines=false", "--plan.horizon=2",
             "--update_cards=false", "--mpc_grips=3"]
    with pytest.raises(ValueError, match=r"--mpc_grips=3 changes MPC's replans, but --mpc=false"):
        main(flags + [f"--output_dir={tmp_path / 'o'}"])
    with pytest.raises(ValueError, match=r"--mpc_grips=0: expected >= 1"):
        main(flags[:-1] + ["--mpc_grips=0", "--mpc=true", f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()
    # 3 grips at horizon 2: every replan looks 2 ahead but the last (1); the first plan is open loop's own,
    # and the warm start pads the previous plan's one remaining grip with the box centre to 2
    out = base / "mpc_grips"
    r = main(flags + [f"--output_dir={out}", "--mpc=true", "--mpc_history=true", "--mpc_warm_start=true"])
    assert r["config"]["mpc_grips"] == 3 and r["config"]["horizon"] == 2
    per_goal = r["methods"]["deform_wm[learned]"]["per_goal"]
    assert all(len(g["actions"]) == 3 and len(g["chamfer_l2_per_grip"]) == 4 for g in per_goal)
    ol = main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'ol'}",
               "--baselines=false", "--plan.horizon=2", "--update_cards=false"])
    assert [g["actions"][0] for g in per_goal] == [g["actions"][0] for g in ol["methods"]["deform_wm[learned]"]["per_goal"]]
    assert "3 grips, each replan 2 ahead at most" in (out / "results.md").read_text()


def test_method_names_for_several_checkpoints():
    from types import SimpleNamespace

    from eval.evaluate import method_names

    pol = lambda enc: SimpleNamespace(config=SimpleNamespace(encoder=enc))  # noqa: E731
    a = Path("/o/learned/checkpoints/000100/pretrained_model")
    b = Path("/o/dinov2/checkpoints/000100/pretrained_model")
    assert method_names([a, b], [pol("learned"), pol("dinov2")]) == ["deform_wm[learned]", "deform_wm[dinov2]"]
    assert method_names([a, b], [pol("learned"), pol("learned")]) == ["deform_wm[learned]@learned", "deform_wm[learned]@dinov2"]
    # --plan.label keeps a planner variant of the same checkpoints apart (eval.quality groups by name)
    assert method_names([a, b], [pol("learned"), pol("learned")], "c64x30") == [
        "deform_wm[learned]+c64x30@learned", "deform_wm[learned]+c64x30@dinov2"]


def test_several_policy_path_flags_are_joined():
    from eval.evaluate import parse_args, split_policy_paths
    from eval.settings import given

    args = parse_args(["--policy.path=a", "--policy.path=b,c", "--sim.n_particles=7", "--sim.material.density=0"])
    assert split_policy_paths(args) == ["a", "b", "c"]
    assert given(args.sim) == {"n_particles": 7, "material": {"density": 0.0}}  # a given 0 is not "unset"
    assert given(args.grip) == {} and given(args.render) == {}


# ---- bad input ------------------------------------------------------------------------------
def test_missing_checkpoint(tmp_path, artefacts):
    _, goals, _ = artefacts
    with pytest.raises(FileNotFoundError, match=r"--policy.path=.*nope: no checkpoint there"):
        main([f"--policy.path={tmp_path / 'nope'}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}"])


def test_cost_pool_override_is_checked(tmp_path, artefacts):
    _, goals, ckpt = artefacts
    with pytest.raises(ValueError, match=r"--plan.cost_pool=9: expected 1\.\.4"):  # 56 px / 14: 4 patches per side
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}",
              "--plan.cost_pool=9"])
    assert not (tmp_path / "o" / "results.json").exists()


def test_cost_levels_override_is_checked(tmp_path, artefacts):
    from eval.evaluate import EvalConfig, load_policy

    _, goals, ckpt = artefacts  # 4 patches per side, cost_pool 2: windows 2, 4 fit, 8 does not
    with pytest.raises(ValueError, match=r"--plan.cost_levels / --plan.cost_pool with .*cem_cost_levels=3: .* = 8 <= 4"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}",
              "--plan.cost_levels=3"])
    assert not (tmp_path / "o" / "results.json").exists()
    args = EvalConfig()
    args.plan.cost_levels = 2
    assert load_policy(ckpt, args).config.cem_cost_levels == 2


@pytest.mark.parametrize("flag, bad, expected, good, field", [
    ("cost_space", "pixels", r"\('latent', 'decoded'\)", "decoded", "cem_cost_space"),  # the tiny learned model has a decoder
    ("cost", "mean", r"\('final', 'sum'\)", "sum", "cem_cost"),
])
def test_cost_overrides_are_checked(tmp_path, artefacts, flag, bad, expected, good, field):
    from eval.evaluate import EvalConfig, load_policy

    _, goals, ckpt = artefacts
    with pytest.raises(ValueError, match=rf"--plan.{flag}='{bad}': expected one of {expected}"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}",
              f"--plan.{flag}={bad}"])
    assert not (tmp_path / "o").exists()
    args = EvalConfig()
    assert getattr(load_policy(ckpt, args).config, field) != good  # the checkpoint's own
    setattr(args.plan, flag, good)
    assert getattr(load_policy(ckpt, args).config, field) == good


def test_goal_set_with_other_particle_count(tmp_path, artefacts):
    _, goals, _ = artefacts  # baselines only (with a checkpoint the flag contradicts it first)
    with pytest.raises(ValueError, match=r"sim.n_particles: goal set has 1000, evaluation has 2000"):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", "--sim.n_particles=2000"])


def test_goal_flags_contradicting_the_goal_set(tmp_path, artefacts):
    _, goals, ckpt = artefacts
    with pytest.raises(ValueError, match=r"--goals.num=5 but the goal set .* has num=2"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", "--goals.num=5"])


def test_policy_trained_on_other_image_size(tmp_path, artefacts):
    import shutil

    _, goals, ckpt = artefacts
    ckpt112 = make_tiny_checkpoint(tmp_path / "run112", image_size=112)
    shutil.copy(ckpt / "deform_sim.json", ckpt112)  # a hand-assembled checkpoint: the 224 px simulator
    with pytest.raises(ValueError, match=r"trained on 112px images .* renders 224px"):
        main([f"--policy.path={ckpt112}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}"])


def test_flag_contradicting_the_checkpoints_simulator(tmp_path, artefacts):
    _, goals, ckpt = artefacts
    with pytest.raises(ValueError, match=r"--sim.grid_size=48 contradicts the checkpoint's training simulator "
                                         r"\(.*deform_sim.json: sim.grid_size=32\)"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", "--sim.grid_size=48"])


def test_checkpoint_without_its_simulator_is_refused(tmp_path, artefacts):
    """No fallback to other settings (it used to evaluate 10k particles for a model trained on 1k)."""
    import shutil

    _, goals, ckpt = artefacts
    ck = tmp_path / "ck" / "pretrained_model"
    shutil.copytree(ckpt, ck)
    (ck / "deform_sim.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"deform_sim.json: missing, so the simulator this policy was trained in"):
        main([f"--policy.path={ck}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}"])


@pytest.mark.parametrize("flag, message", [
    ("--plan.samples=0", r"--plan.samples=0: expected >= 1"),  # used to mean "unset" (a falsy `or`)
    ("--plan.iterations=-1", r"--plan.iterations=-1: expected >= 0"),
    ("--plan.iterations=0 --plan.prior=false", r"--plan.iterations=0 with --plan.prior=False .*needs the prior"),
    ("--plan.horizon=0", r"--plan.horizon=0: expected >= 1"),
    ("--random.draws=0", r"--random.draws=0: expected >= 1"),
    ("--workers=0", r"--workers=0: expected >= 1"),
    ("--plan.pick=last", r"--plan.pick='last': expected one of \('best', 'mean'\)"),
    ("--plan.label=a/b", r"--plan.label='a/b': expected letters, digits"),
    ("--plan.bf16=fast", r"--plan.bf16='fast': expected one of \('auto', 'true', 'false'\)"),
    ("--sim.n_particles=0", r"sim.n_particles=0: expected a positive particle count"),
    ("--render.view_size=0", r"render.view_size=0.0: expected > 0"),
])
def test_numeric_overrides_are_range_checked(tmp_path, artefacts, flag, message):
    _, goals, _ = artefacts  # baselines only: a checkpoint would refuse the sim flags as contradictions
    with pytest.raises(ValueError, match=message):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", *flag.split()])
    assert not (tmp_path / "o").exists()


def test_baselines_only_says_so(tmp_path, artefacts, caplog):
    _, goals, _ = artefacts
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "results.json").write_text("{}")  # stops the run right after the notice
    with pytest.raises(FileExistsError), caplog.at_level("WARNING"):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}"])
    assert "no --policy.path given: evaluating the baselines only" in caplog.text


def test_earlier_results_are_not_replaced(open_loop, artefacts):
    """Reusing the goal set into the same --output_dir (deform-eval's own advice) must not silently
    replace results.json; a stale rollouts.partial.rrd of an interrupted run counts as earlier results."""
    out, _ = open_loop
    _, goals, ckpt = artefacts
    before = (out / "results.json").read_bytes()
    with pytest.raises(FileExistsError, match=r"holds an earlier evaluation \(results.json, .*pass --overwrite=true"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={out}"])
    assert (out / "results.json").read_bytes() == before
    partial = out.parent / "interrupted"
    partial.mkdir()
    (partial / "rollouts.partial.rrd").write_bytes(b"")
    with pytest.raises(FileExistsError, match=r"rollouts.partial.rrd"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={partial}"])


def test_overwrite_removes_the_earlier_run_before_starting(tmp_path, artefacts):
    _, goals, ckpt = artefacts
    out = tmp_path / "o"
    out.mkdir()
    for name in ("results.json", "results.md", "rollouts.rrd"):
        (out / name).write_text("old run")
    with pytest.raises(ValueError, match="contradicts"):  # fails before any work: nothing removed yet
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={out}", "--overwrite=true",
              "--sim.grid_size=48"])
    assert (out / "results.json").read_text() == "old run"
    r = main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={out}", "--overwrite=true",
              "--baselines=false", "--plan.horizon=1", "--update_cards=false"])
    assert list(r["methods"]) == ["deform_wm[learned]"]
    assert json.loads((out / "results.json").read_text())["methods"].keys() == r["methods"].keys()
    assert (out / "rollouts.rrd").read_bytes()[:4] != b"old " and not (out / "rollouts.partial.rrd").exists()


def test_read_only_checkpoint_fails_before_the_work(tmp_path, artefacts, monkeypatch):
    """--update_cards writes into the checkpoint: a read-only one must fail before the work, not after.
    (os.access is patched: the tests may run as root, who can write anywhere.)"""
    _, goals, ckpt = artefacts
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ckpt else real_access(p, mode))
    with pytest.raises(PermissionError, match=r"README.md: not writable.*--update_cards=false"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()


def test_console_script_reports_missing_checkpoint(tmp_path):
    exe = Path(sys.executable).with_name("deform-eval")
    proc = subprocess.run([str(exe), f"--policy.path={tmp_path / 'missing'}", f"--output_dir={tmp_path / 'o'}",
                           *TINY_SIM_FLAGS], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no checkpoint there" in proc.stderr


def test_console_script_shows_its_own_info_lines_and_no_librarys():
    """deform-eval's INFO lines (the simulator settings, the simulator's pinning) reach stderr in a
    process where LeRobot's import has configured the root logger at WARNING; a library's stay out."""
    code = ("import logging, eval.evaluate as e; e.show_info_logs(); "
            "[logging.getLogger(n).info(n + ' says hello') for n in ('deform-eval', 'deform_dataset.sim', 'urllib3')]")
    proc = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parent.parent,
                          env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "deform-eval says hello" in proc.stderr and "deform_dataset.sim says hello" in proc.stderr, proc.stderr
    assert "urllib3 says hello" not in proc.stderr


def test_joint_plan_is_one_method_over_all_checkpoints(artefacts, tmp_path):
    base, goals, ckpt = artefacts
    other = make_tiny_checkpoint(tmp_path / "run_s1")
    out = base / "joint"
    r = main([f"--policy.path={ckpt}", f"--policy.path={other}", f"--goals.path={goals}", f"--output_dir={out}",
              "--plan.joint=true", "--baselines=false", "--plan.horizon=2", "--update_cards=false"])
    (name, m), = r["methods"].items()
    assert name == "deform_wm[learned]+joint@run" and m["kind"] == "joint"
    assert m["checkpoints"] == [str(ckpt), str(other)] and "checkpoint" not in m
    assert all(len(g["actions"]) == 2 for g in m["per_goal"])
    assert all(0 < g["final_latent_cost"] < 10 for g in m["per_goal"])  # relative to the start's cost
    with pytest.raises(ValueError, match="--plan.joint=true needs at least 2"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'joint1'}",
              "--plan.joint=true", "--baselines=false", "--update_cards=false"])
    with pytest.raises(ValueError, match=r"--plan.grad_steps=None / --plan.grad_lr=0.0: expected steps >= 0 and lr > 0"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'gd_lr0'}",
              "--plan.grad_lr=0", "--update_cards=false"])
    assert not (base / "gd_lr0").exists()
    r = main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'gd'}", "--baselines=false",
              "--plan.grad_steps=3", "--plan.grad_lr=0.1", "--plan.grad_starts=2", "--plan.grad_noise=0.05",
              "--plan.grad_draws=2", "--plan.label=gd3", "--update_cards=false"])
    (m,) = r["methods"].values()
    assert m["cem"]["grad_steps"] == 3 and m["cem"]["grad_lr"] == 0.1  # so eval.quality keeps the runs apart
    assert m["cem"]["grad_starts"] == 2 and m["cem"]["grad_noise"] == 0.05 and m["cem"]["grad_draws"] == 2
    with pytest.raises(ValueError, match=r"--plan.grad_noise=-0.1 / --plan.grad_draws=None: expected a finite"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'gd_noise'}",
              "--plan.grad_noise=-0.1", "--update_cards=false"])
    assert not (base / "gd_noise").exists()
    with pytest.raises(ValueError, match=r"--plan.grad_starts=3: expected 1..elites=2 \(of .*run"):
        main([f"--policy.path={ckpt}", f"--goals.path={goals}", f"--output_dir={base / 'gd_starts3'}",
              "--plan.grad_starts=3", "--update_cards=false"])
    assert not (base / "gd_starts3").exists()


def test_prior_dataset_replaces_the_checkpoints_proposals(tmp_path, artefacts, tiny_grip_dataset):  # noqa: F811
    """--plan.prior_dataset: the same checkpoint planning from another dataset's train windows (the
    control for an augmented dataset's model: which proposals vs which model)."""
    from eval.evaluate import EvalConfig, load_policy
    from policies.deform_wm.action_prior import grip_windows

    _, goals, ckpt = artefacts  # plans without the prior, 2 grips
    root, _ = tiny_grip_dataset
    args = EvalConfig()
    args.plan.prior, args.plan.prior_dataset = True, str(root)
    policy = load_policy(ckpt, args)
    assert policy.config.cem_prior
    np.testing.assert_allclose(policy.config.cem_prior_actions, grip_windows(root, None, 2))
    args.plan.prior = None
    with pytest.raises(ValueError, match=r"plans without the prior; add --plan.prior=true"):
        load_policy(ckpt, args)
    with pytest.raises(ValueError, match=r"--plan.prior_dataset=.* with --plan.prior=false"):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", "--plan.prior=false",
              f"--plan.prior_dataset={root}"])
    with pytest.raises(ValueError, match=r"--plan.prior_copies=True with --plan.prior=false"):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", "--plan.prior=false", "--plan.prior_copies=true"])
    args.plan.prior, args.plan.prior_copies = True, True  # no copies in this dataset: the same windows
    np.testing.assert_allclose(load_policy(ckpt, args).config.cem_prior_actions, grip_windows(root, None, 2, copies=True))
    assert load_policy(ckpt, args).config.cem_prior_copies
    with pytest.raises(FileNotFoundError, match=r"--plan.prior_dataset=.*nowhere: no meta/info.json"):
        main([f"--goals.path={goals}", f"--output_dir={tmp_path / 'o'}", f"--plan.prior_dataset={tmp_path / 'nowhere'}"])
    assert not (tmp_path / "o").exists()
