"""Where deform-eval's rollouts run: in the driver's simulator, or as Ray tasks (--executor=ray).

A rollout executes given grips from the start shape and records what they did; rollouts are
independent of each other and know nothing about goals (scoring happens afterwards on the
driver), so each one can be a Ray task on a worker that builds its own simulator once. Planning
stays batched on the driver: only executing the plans (and the baselines' grips) moves. The
simulator is bit-identical for any thread count, so results.json matches the local run.
"""

from __future__ import annotations

import dataclasses

from deform_dataset.distributed import allocated_cpus, fetch, ray_session, save_kernel_cache_once, use_threads
from eval.rollout import GripExecutor, Rollout

_EXECUTOR = None  # one simulator per Ray worker process


def _rollout_task(settings: tuple, out_size: int, actions, where: str) -> Rollout:
    global _EXECUTOR
    from deform_dataset.sim import PlasticineSim

    sim_cfg, grip_cfg, render_cfg = settings
    if _EXECUTOR is None:
        threads = allocated_cpus()
        use_threads(threads)
        sim = PlasticineSim(dataclasses.replace(sim_cfg, num_threads=threads), grip_cfg, render_cfg)
        _EXECUTOR = GripExecutor(sim, out_size)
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

    def run_many(self, jobs: list[tuple]) -> list[Rollout]:
        import ray

        task = ray.remote(_rollout_task).options(num_cpus=self.ray_args.cpus_per_task,
                                                 max_retries=self.ray_args.max_retries, retry_exceptions=True)
        refs = [task.remote(self.settings, self.out_size, actions, where) for actions, where in jobs]
        return [fetch(ref, f"rollout {where!r}", self.ray_args.max_retries) for ref, (_, where) in zip(refs, jobs, strict=True)]


def make_executor(executor: str, ray_args, sim, settings: tuple, out_size: int) -> tuple[GripExecutor, callable]:
    """The executor for --executor, and the function that leaves Ray again (a no-op locally)."""
    if executor == "local":
        return GripExecutor(sim, out_size), lambda: None
    return RayGripExecutor(sim, out_size, settings, ray_args), ray_session(ray_args)
