"""Where deform-eval's rollouts run: in the driver's simulator, or as Ray tasks (--executor=ray).

A rollout executes given grips from the start shape and scores them against a goal; rollouts of
different (goal, method) pairs are independent, so each is one Ray task on a worker that builds
its own simulator once. Planning stays batched on the driver: only executing the plans (and the
baselines' grips) moves. The simulator is bit-identical for any thread count, so results match.
"""

from __future__ import annotations

from typing import Callable

from deform_dataset.distributed import allocated_cpus, fetch, ray_session, save_kernel_cache_once, use_threads

_SIM = None  # one simulator per Ray worker process


def _rollout_task(run_actions: Callable, settings: tuple, goal, actions, out_size: int, label: str):
    global _SIM
    import dataclasses

    from deform_dataset.sim import PlasticineSim

    sim_cfg, grip_cfg, render_cfg = settings
    if _SIM is None:
        threads = allocated_cpus()
        use_threads(threads)
        _SIM = PlasticineSim(dataclasses.replace(sim_cfg, num_threads=threads), grip_cfg, render_cfg)
    rollout = run_actions(_SIM, goal, actions, out_size, label)
    if save_kernel_cache_once():
        _SIM = None
    return rollout


def rollout_runner(executor: str, ray_args, run_actions: Callable, sim, settings: tuple, out_size: int):
    """A function jobs -> iterator of rollouts in job order, jobs = [(goal, actions, label)];
    `run_actions(sim, goal, actions, out_size, label)` is what one job does, here or in a worker.
    Locally each rollout runs when it is asked for; on Ray all are submitted at once."""
    if executor == "local":
        return lambda jobs: (run_actions(sim, g, a, out_size, label) for g, a, label in jobs)

    def on_ray(jobs):
        import ray

        task = ray.remote(_rollout_task).options(num_cpus=ray_args.cpus_per_task, max_retries=ray_args.max_retries,
                                                 retry_exceptions=True)
        refs = [task.remote(run_actions, settings, g, a, out_size, label) for g, a, label in jobs]
        for ref, (g, _, label) in zip(refs, jobs, strict=True):
            yield fetch(ref, f"rollout {label!r} on goal {g.index}", ray_args.max_retries)

    return on_ray


def ray_executor_session(executor: str, ray_args) -> Callable[[], None]:
    """Start or join Ray for --executor=ray; returns the function that leaves it again."""
    if executor == "local":
        return lambda: None
    return ray_session(ray_args)
