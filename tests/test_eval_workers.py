"""deform-eval's simulation processes (--workers): the same goals and results as the driver's own
simulator, a failing rollout's error in the driver, and no process left behind."""

import json
import multiprocessing as mp
import os
import signal
import time

import numpy as np
import pytest
from tests.eval_fixtures import TINY_SIM_FLAGS
from tests.wm_fixtures import TINY_SIM

from deform_dataset.config import GripConfig, RenderConfig, SimConfig
from eval.evaluate import EvalConfig, local_workers, run_cli
from eval.executors import ProcessGripExecutor
from eval.goals import GoalSet


def test_worker_processes_give_the_drivers_goals_and_results(tmp_path, caplog):
    common = [*TINY_SIM_FLAGS, "--goals.num=2", "--goals.min_grips=1", "--goals.max_grips=2", "--random.draws=2",
              "--plan.horizon=1"]
    before = set(mp.active_children())
    run_cli([*common, f"--output_dir={tmp_path / 'one'}", "--workers=1"])
    assert "worker processes" not in caplog.text
    with caplog.at_level("INFO", logger="deform-eval"):
        run_cli([*common, f"--output_dir={tmp_path / 'two'}", "--workers=2"])
    assert "goals, open-loop rollouts and baselines simulated in 2 worker processes (--workers)" in caplog.text
    assert set(mp.active_children()) == before  # the pool ended with the run

    one, two = (GoalSet.load(tmp_path / d / "goals") for d in ("one", "two"))
    assert [len(g.actions) for g in one.goals] == [len(g.actions) for g in two.goals]
    for a, b in zip(one.goals, two.goals, strict=True):
        assert np.array_equal(a.particles, b.particles) and np.array_equal(a.image_512, b.image_512)
        assert np.array_equal(a.actions, b.actions)
    one, two = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("one", "two"))
    assert sorted(one["methods"]) == ["noop", "random", "replay"]
    assert two["methods"] == one["methods"]  # every per-goal metric, bit for bit
    assert one["methods"]["random"]["per_goal"][0]["chamfer_l2"] > 0 == one["methods"]["replay"]["mean"]["chamfer_l2"]


def test_a_failing_rollout_raises_in_the_driver_and_the_workers_end():
    before = set(mp.active_children())
    executor = ProcessGripExecutor(None, 224, (SimConfig(**TINY_SIM), GripConfig(), RenderConfig()), workers=2)
    try:
        with pytest.raises(ValueError, match=r"^grip action \[nan, 0\.0, 0\.0, 0\.0\] is not finite$"):
            executor.run_many([([], "noop"), ([[np.nan, 0.0, 0.0, 0.0]], "nan grip")])
        assert len(set(mp.active_children()) - before) == 2
    finally:
        executor.close()
    assert set(mp.active_children()) == before


def _die(executor) -> None:
    os._exit(3)  # as the kernel's OOM killer would end a worker


def test_a_worker_that_dies_is_an_error_not_a_hang():
    before = set(mp.active_children())
    executor = ProcessGripExecutor(None, 224, (SimConfig(**TINY_SIM), GripConfig(), RenderConfig()), workers=2)
    try:
        with pytest.raises(RuntimeError, match=r"^a simulation worker process died \(.*\); rerun with fewer --workers, "
                                               r"or --workers=1 to simulate in this process$"):
            list(executor.imap(_die, [(), ()]))
    finally:
        executor.close()
    assert set(mp.active_children()) == before


def _ignores_ctrl_c(executor) -> bool:
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def _sleep(executor, seconds: float) -> float:
    time.sleep(seconds)  # a long rollout
    return seconds


def test_ctrl_c_interrupts_the_driver_alone_which_ends_the_workers_at_once():
    """The terminal sends Ctrl-C to every process: the workers ignore it (no traceback of theirs),
    the driver keeps its KeyboardInterrupt, and leaving the executor on it ends the workers' work."""
    before, driver_handler = set(mp.active_children()), signal.getsignal(signal.SIGINT)
    executor = ProcessGripExecutor(None, 224, (SimConfig(**TINY_SIM), GripConfig(), RenderConfig()), workers=2)
    with pytest.raises(KeyboardInterrupt):
        with executor:
            assert list(executor.imap(_ignores_ctrl_c, [(), ()])) == [True, True]
            assert signal.getsignal(signal.SIGINT) is driver_handler
            executor.imap(_sleep, [(120.0,), (120.0,), (120.0,)])
            time.sleep(1.0)  # both workers inside a 120 s job
            start = time.perf_counter()
            raise KeyboardInterrupt
    assert time.perf_counter() - start < 60  # not a wait for the jobs under way
    assert set(mp.active_children()) == before


def test_workers_default_to_one_per_cpu_with_two_goals_each():
    sim, cpus = SimConfig(), SimConfig().processes_for()
    assert local_workers(EvalConfig(), sim, 100) == cpus
    assert local_workers(EvalConfig(), sim, 3) == 1  # one process's threads finish 3 goals as soon
    assert local_workers(EvalConfig(), sim, 4) == min(cpus, 2)
    assert local_workers(EvalConfig(), SimConfig(num_threads=2), 100) == max(1, cpus // 2)
    assert local_workers(EvalConfig(), SimConfig(arch="cuda"), 100) == 1  # one GPU
    assert local_workers(EvalConfig(executor="ray"), sim, 100) == 1  # Ray's tasks instead
    assert local_workers(EvalConfig(workers=5), sim, 100) == 5
    assert local_workers(EvalConfig(workers=5), sim, 1) == 3  # 1 goal x 3 random draws at once
    assert local_workers(EvalConfig(workers=5, baselines=False), sim, 1) == 1
