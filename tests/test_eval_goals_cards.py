"""Goal-set file format and the model-card section, without the simulator."""

import json

import numpy as np
import pytest

from eval.cards import BEGIN, END, insert_evaluation, update_model_card
from eval.goals import Goal, GoalSet


def fake_goal_set(n_particles=50, num=2):
    rng = np.random.default_rng(0)
    goals = [Goal(k, 1_000_000 + k, rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
                  rng.integers(0, 255, (512, 512, 3), dtype=np.uint8), rng.random((n_particles, 3), dtype=np.float32),
                  rng.random((4, 4))) for k in range(num)]
    return GoalSet(goals, {"n_particles": n_particles, "grid_size": 32, "arch": "cpu", "material": {"yield_stress": 50.0}},
                   {"x_range": [-0.06, 0.06]}, {"out_size": 224}, 4, 6)


def test_goal_set_round_trip(tmp_path):
    gs = fake_goal_set()
    gs.save(tmp_path / "goals")
    meta = json.loads((tmp_path / "goals" / "goals.json").read_text())
    assert meta["seeds"] == [1_000_000, 1_000_001] and meta["n_particles"] == 50 and meta["num_grips"] == [4, 4]
    back = GoalSet.load(tmp_path / "goals")
    for a, b in zip(gs.goals, back.goals, strict=True):
        np.testing.assert_array_equal(a.image_224, b.image_224)
        np.testing.assert_array_equal(a.particles, b.particles)
        np.testing.assert_array_equal(a.actions, b.actions)  # float64, exact: replay must reproduce the goal
        assert b.actions.dtype == np.float64 and a.seed == b.seed
    with pytest.raises(FileExistsError, match="already exists"):
        gs.save(tmp_path / "goals")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left behind


def test_goal_set_mismatch_is_refused(tmp_path):
    gs = fake_goal_set()
    sim = dict(gs.sim, n_particles=1000, num_threads=2, arch="cuda")  # arch/threads do not matter
    with pytest.raises(ValueError, match=r"sim.n_particles: goal set has 50, evaluation has 1000"):
        gs.check_compatible(sim, gs.grip, gs.render, "here")
    gs.check_compatible(dict(gs.sim, arch="cuda"), gs.grip, gs.render, "here")  # no error
    with pytest.raises(ValueError, match=r"sim.material.yield_stress"):
        gs.check_compatible(dict(gs.sim, material={"yield_stress": 60.0}), gs.grip, gs.render, "here")


def test_goal_set_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="goals.json"):
        GoalSet.load(tmp_path)
    fake_goal_set().save(tmp_path / "g")
    meta = json.loads((tmp_path / "g" / "goals.json").read_text())
    meta["n_particles"] = 60
    (tmp_path / "g" / "goals.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"goal_0.npz: particles shape \(50, 3\), expected \(60, 3\)"):
        GoalSet.load(tmp_path / "g")
    (tmp_path / "g" / "goal_1.npz").unlink()
    meta["n_particles"] = 50
    (tmp_path / "g" / "goals.json").write_text(json.dumps(meta))
    with pytest.raises(FileNotFoundError, match="goal_1.npz: missing"):
        GoalSet.load(tmp_path / "g")


CARD = "# deform_wm\n\nIntro.\n\n## Evaluation\n\n{{evaluation}}\n\n## Training\n\nLoss curves.\n"


def test_card_placeholder_then_rerun_replaces_only_the_block(tmp_path):
    once = insert_evaluation(CARD, "| a | 1 |")
    assert "{{evaluation}}" not in once and "| a | 1 |" in once and "Loss curves." in once and "Intro." in once
    twice = insert_evaluation(once, "| b | 2 |")
    assert "| a | 1 |" not in twice and "| b | 2 |" in twice
    assert twice.count(BEGIN) == 1 and twice.count(END) == 1
    assert twice.replace("| b | 2 |", "X") == once.replace("| a | 1 |", "X")  # nothing else changed


def test_card_without_placeholder():
    heading = insert_evaluation("# m\n\n## Evaluation\n\nold text\n\n## Limits\n\nkeep\n", "new")
    assert "old text" not in heading and "new" in heading and "## Limits\n\nkeep" in heading
    appended = insert_evaluation("# m\n\nbody\n", "new")
    assert appended.startswith("# m\n\nbody\n") and appended.rstrip().endswith(END) and "## Evaluation" in appended


def test_update_model_card_writes_atomically(tmp_path):
    (tmp_path / "README.md").write_text(CARD)
    update_model_card(tmp_path, "table")
    assert "table" in (tmp_path / "README.md").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]

