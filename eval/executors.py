"""Where deform-eval's rollouts run: in worker processes on this machine (--workers, one per CPU
by default), in the driver's simulator (--workers=1), or as Ray tasks (--executor=ray).

A rollout executes given grips from the start shape and records what they did; rollouts are
independent of each other and know nothing about goals (scoring happens afterwards on the
driver), so each one can run in a worker that builds its own simulator once. Planning stays
batched on the driver: only executing the plans (and the baselines' grips, and making the goals)
moves; MPC's single grips and the oracle stay in the driver's simulator. The simulator is
bit-identical for any thread count, so results.json is the same wherever the rollouts ran.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import signal
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from deform_dataset.distributed import allocated_cpus, fetch, ray_session, save_kernel_cache_once, use_threads
from eval.rollout import GripExecutor, Rollout

_EXECUTOR = None  # one simulator per worker process (local pool or Ray)


def _start_worker(settings: tuple, out_size: int) -> None:
    global _EXECUTOR
    from deform_dataset.sim import PlasticineSim

    sim_cfg, grip_cfg, render_cfg = settings
    _EXECUTOR = GripExecutor(PlasticineSim(sim_cfg, grip_cfg, render_cfg), out_size)


def _call(fn_and_job: tuple):
    fn, job = fn_and_job
    return fn(_EXECUTOR, *job)


@contextlib.contextmanager
def sigint_ignored_by_children():
    """Processes started inside inherit an ignored SIGINT (Python keeps an inherited SIG_IGN), so a
    Ctrl-C, which the terminal sends to every process of the group, interrupts the driver alone:
    it then ends the workers (close), where each would print its own KeyboardInterrupt traceback."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class ProcessGripExecutor(GripExecutor):
    """GripExecutor whose imap (rollouts, goals) runs in `workers` processes with a simulator of
    their own at sim.num_threads (1 unless set) each, started at the first call with two or more
    jobs: one-thread processes keep a core busy each, where the driver's one Taichi process does not."""

    def __init__(self, sim, out_size: int, settings: tuple, workers: int):
        super().__init__(sim, out_size)
        sim_cfg = settings[0]
        self.settings = (dataclasses.replace(sim_cfg, num_threads=sim_cfg.num_threads or 1), *settings[1:])
        self.workers, self._pool = workers, None

    def imap(self, fn, jobs: list[tuple]):
        if len(jobs) < 2:
            return super().imap(fn, jobs)
        if self._pool is None:  # spawn: Taichi's runtime does not survive fork
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_start_worker,
                                             initargs=(self.settings, self.out_size))
        with sigint_ignored_by_children():  # map() submits every job, which starts the processes
            results = self._pool.map(_call, [(fn, job) for job in jobs])
        return self._in_order(results)

    def _in_order(self, results):
        try:
            yield from results
        except BrokenProcessPool as e:  # a killed worker (e.g. out of memory) breaks the pool, never hangs it
            raise RuntimeError(f"a simulation worker process died ({e}); rerun with fewer --workers, or --workers=1 "
                               "to simulate in this process") from e

    def close(self, failed: bool = False) -> None:
        if self._pool is None:
            return
        if failed:  # the workers ignore Ctrl-C: end them rather than wait for their rollouts
            for process in list((self._pool._processes or {}).values()):  # Python 3.14's terminate_workers()
                process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = None


def _rollout_task(settings: tuple, out_size: int, actions, where: str) -> Rollout:
    global _EXECUTOR
    if _EXECUTOR is None:
        threads = allocated_cpus()
        use_threads(threads)
        _start_worker((dataclasses.replace(settings[0], num_threads=threads), *settings[1:]), out_size)
    rollout = _EXECUTOR.run(actions, where)
    if save_kernel_cache_once():
        _EXECUTOR = None
    return rollout


class RayGripExecutor(GripExecutor):
    """GripExecutor whose run_many submits every rollout as one Ray task (all at once) and returns
    them in job order; single grips (MPC) and start() still run in the driver's simulator."""

    def __init__(self, sim, out_size: int, settings: tuple, ray_args):
        super().__init__(sim, out_size)
        self.settings, self.ray_args = settings, ray_args
        self._leave_ray = ray_session(ray_args)  # joins (or starts) Ray now; close() leaves it again

    def close(self, failed: bool = False) -> None:
        self._leave_ray()

    def run_many(self, jobs: list[tuple]) -> list[Rollout]:
        import ray

        task = ray.remote(_rollout_task).options(num_cpus=self.ray_args.cpus_per_task,
                                                 max_retries=self.ray_args.max_retries, retry_exceptions=True)
        refs = [task.remote(self.settings, self.out_size, actions, where) for actions, where in jobs]
        return [fetch(ref, f"rollout {where!r}", self.ray_args.max_retries) for ref, (_, where) in zip(refs, jobs, strict=True)]


def default_workers(sim_cfg, n_goals: int) -> int:
    """One simulation process per CPU (SimConfig.processes_for), with at least two goals each:
    starting them costs ~10 s on 2 cores, and with few goals their last round leaves CPUs idle
    (deform-eval, 3 goals: 0.97x / 1.25x one process's time; 12 goals: 0.75x / 0.81x; session 58)."""
    return min(sim_cfg.processes_for(), max(1, n_goals // 2))


def make_executor(executor: str, ray_args, workers: int, sim, settings: tuple, out_size: int) -> GripExecutor:
    """The executor for --executor and --workers; close() it when done."""
    if executor == "ray":
        return RayGripExecutor(sim, out_size, settings, ray_args)
    if workers > 1:
        return ProcessGripExecutor(sim, out_size, settings, workers)
    return GripExecutor(sim, out_size)
