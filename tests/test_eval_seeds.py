"""eval.seeds: mean and std over training seeds, grouped by encoder, and the quality bar line;
eval.quality: the oracle's own JSON joins the suite it was run on, and results that do not pair are refused."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from eval.quality import collect_by_suite, from_oracle_bound
from eval.quality import main as quality_main
from eval.seeds import seeds_table


def run(cd):
    return {"mean": {"chamfer_sq": cd * cd, "chamfer_l2": cd, "image_mse": 10 * cd}}


def test_seeds_are_grouped_by_encoder_with_mean_and_std():
    results = {"methods": {"deform_wm[learned]@a": run(0.01), "deform_wm[learned]@b": run(0.03),
                           "random": run(0.05), "noop": run(0.08)}}
    table = seeds_table(results)
    row = next(line for line in table.splitlines() if line.startswith("| deform_wm[learned]"))
    assert "| 2 |" in row and "0.02 ± 0.01" in row  # mean of 0.01 and 0.03, population std 0.01
    assert "learned / random mean CD (mean-L2): 0.400 (meets the bar of <= 0.5); learned / noop: 0.250" in table
    # squared: mean over seeds of 1e-4 and 9e-4 = 5e-4 vs 25e-4
    assert "learned / random mean CD (squared, the paper's form): 0.200 (meets the bar" in table


def test_missing_the_bar_is_said():
    results = {"methods": {"deform_wm[learned]@a": run(0.04), "random": run(0.05)}}
    table = seeds_table(results)
    assert "(mean-L2): 0.800 (misses the bar of <= 0.5)\n" in table  # no noop: no noop ratio
    assert "(squared, the paper's form): 0.640 (misses the bar" in table


def test_oracle_bound_json_joins_the_suite_it_was_run_on(tmp_path):
    """benchmarks/oracle_bound.py's JSON names goal folders, whose goals.json keeps the seed base and grip
    counts but not the suite's name: its oracle must land in deform-eval's suite of the same goals. Oracles
    of different searches get a column each, never one merged figure; a file that does not record
    keep_elites (written before elite reuse) is named as the classic search it ran."""
    goals = tmp_path / "goals"
    goals.mkdir()
    (goals / "goals.json").write_text(json.dumps({"seed_base": 3_000_000, "min_grips": 3, "max_grips": 3}))
    oracle = tmp_path / "oracle.json"
    oracle.write_text(json.dumps({"budget": {"samples": 16, "iterations": 5, "keep_elites": 4}, "cost": "chamfer_l2", str(goals): {
        "0": {"seed": 3_000_000, "oracle_chamfer_l2": 0.010}, "1": {"seed": 3_000_001, "oracle_chamfer_l2": 0.030}}}))
    primed = tmp_path / "primed.json"  # a classic search with a data prior, on goal 0 only, with its trace
    primed.write_text(json.dumps({"budget": {"samples": 16, "iterations": 3, "prior": "data"}, "cost": "chamfer_l2",
                                  str(goals): {"0": {"seed": 3_000_000, "oracle_chamfer_l2": 0.008, "prior_cost": 0.02,
                                                     "cem_costs": [0.03, 0.01, 0.008]}}}))
    seeds = [3_000_000, 3_000_001, 3_000_002]

    def per_goal(cds):
        return {"per_goal": [{"seed": s, "chamfer_l2": cd} for s, cd in zip(seeds, cds, strict=True)]}
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"goal_set": {"seeds": seeds, "min_grips": 3, "max_grips": 3, "suite": "in_horizon"},
                                   "methods": {"noop": per_goal([0.04, 0.04, 0.04]),
                                               "deform_wm[learned]@a_s0": per_goal([0.02, 0.04, 0.01])}}))
    with contextlib.redirect_stdout(io.StringIO()) as out:
        quality_main([str(results), str(oracle)])
    table = out.getvalue()
    assert "### suite in_horizon (3 goals)" in table and "grips" not in table  # one suite, not a "3-3 grips" one
    row = next(line for line in table.splitlines() if line.startswith("| deform_wm[learned]@a"))
    assert "| 1.500 (2 goals) |" in row  # (0.02 + 0.04) / (0.010 + 0.030) on the oracle's 2 goals

    png = tmp_path / "traces.png"
    with contextlib.redirect_stdout(io.StringIO()) as out:
        quality_main([str(results), str(oracle), str(primed), "--per_goal", f"--plot={png}"])
    lines = out.getvalue().splitlines()
    header = next(line for line in lines if line.startswith("| configuration"))
    assert "| / oracle[16x3+prior keep_elites 0] | / oracle[16x5] |" in header
    row = next(line for line in lines if line.startswith("| deform_wm[learned]@a"))
    assert "| 2.500 (1 goals) | 1.500 (2 goals) |" in row  # 0.02 / 0.008 on goal 0 alone
    goal0 = next(line for line in lines if line.startswith("| 3000000 |"))  # per goal: noop, oracles, model
    assert goal0 == "| 3000000 | 0.0400 | 0.200 | 0.250 | 0.500 (1) |"
    assert next(line for line in lines if line.startswith("| 3000001 |")) == "| 3000001 | 0.0400 | - | 0.750 | 1.000 (1) |"
    assert png.stat().st_size > 10_000 and f"wrote {png}" in lines
    trace = collect_by_suite(from_oracle_bound(json.loads(primed.read_text())))["in_horizon"]["traces"]
    np.testing.assert_allclose(trace["oracle[16x3+prior keep_elites 0]"][3_000_000], [0.02, 0.02, 0.01, 0.008])  # best so far


def test_results_that_do_not_pair_are_refused_by_name(tmp_path):
    """eval.quality merges results files per goal: it must never put two different methods under one
    name (the same checkpoint planned 16 x 20 and 16 x 40 without --plan.label), pair goals simulated in
    other physics, or keep one of two disagreeing measurements of one goal. Each is an error naming both
    files and what differs; the same file twice, or an older file lacking a setting, still merges."""
    seeds = [3_000_000, 3_000_001]
    physics = {"sim": {"n_particles": 3000, "num_threads": 1}, "grip": {"length": 0.04}, "image_size": 64}

    def write(name, cds, iterations=20, config=None, oracle_elites=None):
        per_goal = [{"seed": s, "chamfer_l2": cd} for s, cd in zip(seeds, cds, strict=True)]
        methods = {"noop": {"kind": "noop", "per_goal": [{"seed": s, "chamfer_l2": 0.04} for s in seeds]},
                   "deform_wm[learned]": {"kind": "policy", "checkpoint": "ckpt", "per_goal": per_goal,
                                          "cem": {"samples": 16, "iterations": iterations, "elites": 4}}}
        if oracle_elites is not None:
            methods["oracle"] = {"kind": "oracle", "per_goal": per_goal, "scenes": oracle_elites,
                                 "cem": {"samples": 16, "iterations": 5, "elites": oracle_elites,
                                         "keep_elites": oracle_elites, "seed": 0}}
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"config": physics | {"mpc": False, "plan_seed": 0} | (config or {}),
                                    "goal_set": {"seeds": seeds, "min_grips": 3, "max_grips": 3, "suite": "in_horizon"},
                                    "methods": methods}))
        return str(path)

    def table(*paths):
        with contextlib.redirect_stdout(io.StringIO()) as out:
            quality_main(list(paths))
        return out.getvalue()

    a = write("a", [0.02, 0.03], config={"mpc_history": False})
    assert table(a, a) == table(a)  # the same results twice: nothing to tell apart
    older = tmp_path / "older.json"  # a file from before the plan seed and the physics were recorded
    data = json.loads(Path(a).read_text())
    data["config"] = {"mpc": False}
    older.write_text(json.dumps(data))
    assert "| deform_wm[learned] | 1 |" in table(a, str(older))
    # the camera and the thread count change the images and the time, not the physics
    assert table(a, write("camera", [0.02, 0.03], config={"image_size": 224, "sim": {"n_particles": 3000}})) == table(a)

    refusals = {write("b", [0.01, 0.03], iterations=40): ("iterations: 20 vs 40", "--plan.label=NAME"),
                write("c", [0.02, 0.03], config={"mpc": True}): ("mpc: False vs True",),
                write("c2", [0.02, 0.03], config={"mpc_history": True}): ("mpc_history: False vs True",),
                write("d", [0.02, 0.025]): ("goal seed 3000001", "0.030000", "0.025000"),
                write("e", [0.02, 0.03], config={"sim": {"n_particles": 10000}}): ("sim.n_particles: 3000 vs 10000",
                                                                                   "different physics")}
    for path, expected in refusals.items():
        with pytest.raises(SystemExit) as e:
            table(a, path)
        assert a in str(e.value) and path in str(e.value), e.value
        for text in expected:
            assert text in str(e.value), e.value

    # two oracle searches that differ in their elites are two columns, not one merged figure
    lines = table(write("f", [0.02, 0.03], oracle_elites=4), write("g", [0.02, 0.03], oracle_elites=8)).splitlines()
    header = next(line for line in lines if line.startswith("| configuration"))
    assert "| / oracle[16x5 elites 8] | / oracle[16x5] |" in header


def test_planner_seeds_are_more_runs_of_one_configuration(tmp_path):
    """The same checkpoint and label planned with --plan.seed 0 and 1 (other CEM draws) is one configuration
    with two runs, not a refusal and not two configurations: the seeds column counts training x planner
    seeds, the CD is the mean over both, and a line gives / noop per planner seed."""
    seeds = [3_000_000, 3_000_001]

    def write(name, method, plan_seed, cds):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({
            "config": {"mpc": False, "plan_seed": plan_seed},
            "goal_set": {"seeds": seeds, "min_grips": 3, "max_grips": 3, "suite": "in_horizon"},
            "methods": {"noop": {"kind": "noop", "per_goal": [{"seed": s, "chamfer_l2": 0.05} for s in seeds]},
                        method: {"kind": "policy", "checkpoint": method, "cem": {"samples": 16},
                                 "per_goal": [{"seed": s, "chamfer_l2": c} for s, c in zip(seeds, cds, strict=True)]}}}))
        return str(path)

    files = [write(f"r{t}{p}", f"deform_wm[learned]+gd@run_s{t}", p, [0.02 + 0.002 * t + 0.004 * p, 0.03])
             for t in (0, 1) for p in (0, 1)]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        quality_main(files)
    lines = out.getvalue().splitlines()
    row = next(line for line in lines if line.startswith("| deform_wm[learned]+gd@run |"))
    assert "| 2 x 2 planner |" in row
    assert "| 0.0265 ± 0.0011 | 0.530 ± 0.022 |" in row  # CD per run: 0.025, 0.026 (plan seed 0), 0.027, 0.028
    assert [line for line in lines if "per planner seed" in line] == [
        "deform_wm[learned]+gd@run, / noop per planner seed: 0: 0.510 ± 0.010 (2 runs); 1: 0.550 ± 0.010 (2 runs)"]
    with contextlib.redirect_stdout(io.StringIO()) as out:  # not every training x planner pair
        quality_main(files[:3])
    lines = out.getvalue().splitlines()
    assert any(line.startswith("| deform_wm[learned]+gd@run | 3 (2 trained, 2 planner) |") for line in lines)
    assert [line for line in lines if "per planner seed" in line] == [  # planner seed 1: (0.024 + 0.03) / 2 / 0.05
        "deform_wm[learned]+gd@run, / noop per planner seed: 0: 0.510 ± 0.010 (2 runs); 1: 0.540 (1 run)"]
    with contextlib.redirect_stdout(io.StringIO()) as out:  # one planner seed: as before
        quality_main(files[::2])
    assert any(line.startswith("| deform_wm[learned]+gd@run | 2 |") for line in out.getvalue().splitlines())


def test_per_grip_curves_are_each_runs_mean_over_noop(tmp_path):
    """--per_grip: per configuration, the mean over the goals of the distance after each grip over no-op's
    mean on those goals, mean ± std over its runs (not the quality table's ratio of the final distance);
    --per_grip_plot draws it as a PNG."""
    seeds = [4_000_000, 4_000_001]

    def write(name, method, per_grip):
        path = tmp_path / f"{name}.json"
        per_goal = [{"seed": s, "chamfer_l2": g[-1], "chamfer_l2_per_grip": g} for s, g in zip(seeds, per_grip, strict=True)]
        path.write_text(json.dumps({
            "config": {"mpc": True}, "goal_set": {"seeds": seeds, "min_grips": 4, "max_grips": 6, "suite": "ood"},
            "methods": {"noop": {"kind": "noop",
                                 "per_goal": [{"seed": s, "chamfer_l2": c} for s, c in zip(seeds, (0.04, 0.02))]},
                        method: {"kind": "policy", "checkpoint": method, "cem": {"samples": 16}, "per_goal": per_goal}}}))
        return str(path)

    files = [write("a", "deform_wm[learned]+mpc@run_s0", [[0.04, 0.03, 0.02], [0.02, 0.02, 0.01]]),
             write("b", "deform_wm[learned]+mpc@run_s1", [[0.04, 0.03, 0.03], [0.02, 0.01, 0.03]])]
    png = tmp_path / "grips.png"
    with contextlib.redirect_stdout(io.StringIO()) as out:
        quality_main([*files, "--per_grip", f"--per_grip_plot={png}"])
    lines = out.getvalue().splitlines()
    table = lines[lines.index("### suite ood: Chamfer / no-op after each grip") :]
    assert table[2:5] == ["| configuration | runs | grip 1 | grip 2 |", "|---|---|---|---|",
                          # no-op's mean 0.03; grip 1: (0.03 + 0.02) / 2 / 0.03 = 0.833 and (0.03 + 0.01) / 2 / 0.03 = 0.667
                          "| deform_wm[learned]+mpc@run | 2 | 0.750 ± 0.083 | 0.750 ± 0.250 |"]
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
