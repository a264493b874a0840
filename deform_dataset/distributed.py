"""Scale-out for deform-export on engines people already run: Ray tasks and episode shards.

Episodes are seed-addressed (episode i uses seed + i), so each one is an independent Ray task,
and a shard `--episode_range=a:b` is the export of episodes a..b-1 as a dataset of its own
(`deform_dataset.merge` puts shards back together). The driver keeps writing the LeRobot
datasets exactly as the local path does: only the simulation moves.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

EXECUTORS = ("local", "ray")


@dataclass
class RayArgs:
    address: str | None = None  # "auto", "host:port" of a running cluster, or None: start a local instance
    num_cpus: int | None = None  # CPUs of the local instance (address None); None: Ray's default (all)
    cpus_per_task: int = 1  # CPUs each task gets; torch and Taichi use exactly this many threads
    max_retries: int = 2  # a task that fails or whose worker dies is retried this many times

    def validate(self, flag: str = "--ray") -> None:
        if self.cpus_per_task < 1:
            raise ValueError(f"{flag}.cpus_per_task={self.cpus_per_task}: expected >= 1")
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ValueError(f"{flag}.num_cpus={self.num_cpus}: expected >= 1")
        if self.max_retries < 0:
            raise ValueError(f"{flag}.max_retries={self.max_retries}: expected >= 0")
        if self.address is not None and self.num_cpus is not None:
            raise ValueError(f"{flag}.num_cpus={self.num_cpus} only applies to a local instance; a cluster at "
                             f"{flag}.address={self.address} has its own CPUs: drop one of the two flags")


def check_executor(executor: str, ray: RayArgs) -> None:
    if executor not in EXECUTORS:
        raise ValueError(f"--executor={executor!r}: expected one of {list(EXECUTORS)}")
    if executor == "ray":
        ray.validate()


# ---- Ray plumbing shared by deform-export and deform-eval --------------------------------------
def ray_session(args: RayArgs):
    """Connect to (or start) Ray; returns a function that undoes what this call did."""
    if not args.address:  # a local instance stays on the loopback address (read when Ray is imported)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--executor=ray needs Ray: pip install 'deform-wm[distributed]'") from e
    if ray.is_initialized():  # the caller's own session (e.g. ray.init(num_cpus=2) in a test)
        return lambda: None
    # address "local": a new instance of our own, never one that another program started here
    kwargs = {"address": args.address} if args.address else {"address": "local", "num_cpus": args.num_cpus}
    try:
        ray.init(**kwargs, include_dashboard=False, logging_level="warning", log_to_driver=False)
    except ConnectionError as e:
        raise RuntimeError(f"--ray.address={args.address}: no Ray cluster there ({e})") from e
    return ray.shutdown


def allocated_cpus() -> int:
    """CPUs Ray gave the running task; torch and Taichi threads follow it, not the machine's count."""
    import ray

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1)
    return max(1, int(cpus))


def use_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)


_CACHE_SAVED = False


def save_kernel_cache_once() -> bool:
    """Taichi writes its offline kernel cache when its runtime is finalised, which a Ray worker
    (killed at shutdown) never does, so every run would compile again (minutes on a busy CPU).
    Finalise once per worker after the first use; returns True when it did (the caller's
    simulator is then gone and must be rebuilt, from the cache)."""
    global _CACHE_SAVED
    if _CACHE_SAVED:
        return False
    import taichi as ti

    from deform_dataset import sim

    ti.reset()
    sim._TI_SETTINGS = None  # the next PlasticineSim initialises Taichi again
    _CACHE_SAVED = True
    return True


def fetch(ref, what: str, max_retries: int):
    """ray.get, with a task that still fails after its retries named in a RuntimeError."""
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayError as e:
        cause = getattr(e, "cause", None) or e
        last = (str(cause).strip().splitlines() or [""])[-1]
        raise RuntimeError(f"{what} failed on Ray after {max_retries + 1} tries: {type(cause).__name__}: {last}") from e


# ---- deform-export's Ray executor ---------------------------------------------------------------
def _simulate_task(cfg, index: int) -> bytes:
    """One episode in a Ray worker, with the task's CPUs; returns the staging-cache file's bytes
    (the driver stores it, so workers need no shared file system)."""
    from deform_dataset import export

    threads = allocated_cpus()
    use_threads(threads)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, num_threads=threads))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episode.npz"
        export._simulate((cfg, index, path))
        if save_kernel_cache_once():
            export._SIM = (None, None)
        return path.read_bytes()


def simulate_on_ray(cfg, jobs: list[tuple], progress: Callable[[], None]) -> None:
    """Run `jobs` = [(cfg, index, cache_path)] as Ray tasks; each finished episode lands in the
    cache as soon as it arrives, so an interrupted run resumes from there."""
    import ray

    close = ray_session(cfg.ray)
    try:
        task = ray.remote(_simulate_task).options(num_cpus=cfg.ray.cpus_per_task, max_retries=cfg.ray.max_retries,
                                                  retry_exceptions=True)
        cfg_ref = ray.put(cfg)
        pending = {task.remote(cfg_ref, i): (i, path) for _, i, path in jobs}
        while pending:  # store episodes in the order they finish
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            index, path = pending.pop(ref)
            data = fetch(ref, f"episode {index} (seed {cfg.seed + index})", cfg.ray.max_retries)
            tmp = path.with_suffix(".tmp.npz")
            tmp.write_bytes(data)
            os.replace(tmp, path)  # a cached episode is complete or absent
            progress()
    finally:
        close()


# ---- shards -------------------------------------------------------------------------------------
def episode_range(cfg) -> tuple[int, int] | None:
    """The episodes [a, b) this job writes, from --episode_range=a:b or --shard=i/n; None: all."""
    if cfg.episode_range is not None and cfg.shard is not None:
        raise ValueError(f"--episode_range={cfg.episode_range} and --shard={cfg.shard}: give one of the two")
    if cfg.shard is not None:
        i, n = _two_ints(cfg.shard, "/", "--shard", "i/n, e.g. 0/4 (shard i of n, from 0)")
        if not 0 <= i < n <= cfg.episodes:
            raise ValueError(f"--shard={cfg.shard}: expected 0 <= i < n <= episodes={cfg.episodes}")
        return i * cfg.episodes // n, (i + 1) * cfg.episodes // n
    if cfg.episode_range is not None:
        a, b = _two_ints(cfg.episode_range, ":", "--episode_range", "a:b, e.g. 0:10 (episodes a..b-1)")
        if not 0 <= a < b <= cfg.episodes:
            raise ValueError(f"--episode_range={cfg.episode_range}: expected 0 <= a < b <= episodes={cfg.episodes}")
        return a, b
    return None


def _two_ints(value, sep: str, flag: str, expected: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in str(value).split(sep))
    except ValueError:
        raise ValueError(f"{flag}={value!r}: expected {expected}") from None
    return a, b


def select_episodes(cfg):
    """The export of episodes [a, b) of `cfg` as a dataset of its own: the same seeds (seed + a on),
    and the part of the validation split (the last `val_episodes` of all) that falls inside."""
    span = episode_range(cfg)
    if span is None:
        return cfg
    a, b = span
    first_val = cfg.episodes - cfg.val_episodes
    return dataclasses.replace(cfg, seed=cfg.seed + a, episodes=b - a, val_episodes=max(0, b - max(a, first_val)),
                               episode_range=None, shard=None)
