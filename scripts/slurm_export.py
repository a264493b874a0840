#!/usr/bin/env python
"""deform-export on a Slurm array, the way LeRobot ports large datasets: datatrove runs one shard
per task (`--shard=rank/tasks`), then one job merges the shards with `deform-merge`
(LeRobot's aggregate_datasets plus the particle sidecar and meta/deform_sim.json).

    # on a Slurm login node: 16 array tasks of 4 CPUs, then the merge once they all succeeded
    python scripts/slurm_export.py --root=/scratch/plasticine_2k --tasks=16 --slurm \
        --partition=cpu --time=04:00:00 --cpus_per_task=4 -- --episodes=2000 --val_episodes=200
    # the same pipeline on this machine (datatrove's LocalPipelineExecutor)
    python scripts/slurm_export.py --root=outputs/datasets/plasticine_grips --tasks=2 --workers=1 -- --episodes=60

Flags after `--` go to every deform-export shard unchanged. Shards land in <root>_shards/; they
are kept after the merge (delete them once the merged dataset looks right). Re-running the same
command skips the shards that already finished (datatrove's completion records in --logs_dir),
and an interrupted shard resumes from its own staging cache.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from datatrove.executor import LocalPipelineExecutor
from datatrove.executor.slurm import SlurmPipelineExecutor
from datatrove.pipeline.base import PipelineStep


def shard_root(root: Path, rank: int) -> Path:
    return Path(f"{root}_shards") / f"shard-{rank:05d}"


class ExportShard(PipelineStep):
    name = "deform-export shard"

    def __init__(self, root: str, export_args: list[str], threads: int):
        super().__init__()
        self.root, self.export_args, self.threads = Path(root), list(export_args), threads

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        import draccus

        from deform_dataset.export import ExportConfig, export

        args = [*self.export_args, f"--root={shard_root(self.root, rank)}", f"--shard={rank}/{world_size}"]
        cfg = draccus.parse(config_class=ExportConfig, args=args)
        # A task uses the CPUs it was given, not the machine's (deform-export's default would count
        # every CPU of a shared node): by default one one-thread simulation process per CPU.
        cfg.workers = cfg.resolved_workers(cpus=self.threads)
        cfg.sim.num_threads = cfg.sim.num_threads or max(1, self.threads // cfg.workers)
        export(cfg, command=" ".join(["deform-export", *args]))


class MergeShards(PipelineStep):
    name = "deform-merge"

    def __init__(self, root: str, tasks: int, repo_id: str):
        super().__init__()
        self.root, self.tasks, self.repo_id = Path(root), tasks, repo_id

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        from deform_dataset.merge import MergeConfig, merge

        shards = ",".join(str(shard_root(self.root, r)) for r in range(self.tasks))
        merge(MergeConfig(shards=shards, root=self.root, repo_id=self.repo_id))


def executors(args, export_args: list[str]):
    logs = Path(args.logs_dir or f"{args.root}_shards/logs")
    merge = [MergeShards(args.root, args.tasks, args.repo_id)]
    if not args.slurm:
        running = min(args.tasks, args.workers if args.workers > 0 else args.tasks)
        shards = [ExportShard(args.root, export_args, threads=max(1, len(os.sched_getaffinity(0)) // running))]
        first = LocalPipelineExecutor(shards, tasks=args.tasks, workers=args.workers, logging_dir=str(logs / "export"))
        # Not depends=: datatrove would wait forever for a shard that failed; check, then merge.
        return first, LocalPipelineExecutor(merge, tasks=1, logging_dir=str(logs / "merge"))
    common = dict(partition=args.partition, time=args.time, cpus_per_task=args.cpus_per_task,
                  mem_per_cpu_gb=args.mem_per_cpu_gb, venv_path=args.venv_path,
                  slurm_logs_folder=str(logs / "slurm"))
    shards = [ExportShard(args.root, export_args, threads=args.cpus_per_task)]
    first = SlurmPipelineExecutor(shards, tasks=args.tasks, workers=args.workers, job_name="deform-export",
                                  logging_dir=str(logs / "export"), **common)
    return None, SlurmPipelineExecutor(merge, tasks=1, job_name="deform-merge", logging_dir=str(logs / "merge"),
                                       depends=first, **common)  # submits the array, then the merge after it


def parse(argv: list[str]):
    own, export_args = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="the merged dataset (shards go to <root>_shards/)")
    p.add_argument("--repo_id", default="local/plasticine_grips")
    p.add_argument("--tasks", type=int, required=True, help="number of shards (one datatrove task each)")
    p.add_argument("--workers", type=int, default=-1, help="tasks running at once (-1: all)")
    p.add_argument("--slurm", action="store_true", help="submit to Slurm (default: run here)")
    p.add_argument("--partition", default="cpu")
    p.add_argument("--time", default="04:00:00")
    p.add_argument("--cpus_per_task", type=int, default=4)
    p.add_argument("--mem_per_cpu_gb", type=int, default=4)
    p.add_argument("--venv_path", default=None, help="activated in each Slurm job (e.g. .venv/bin/activate)")
    p.add_argument("--logs_dir", default=None, help="datatrove logs and completion records (<root>_shards/logs)")
    args = p.parse_args(own)
    for flag in ("--root", "--repo_id", "--shard", "--episode_range", "--executor"):
        if any(a.startswith(flag + "=") or a == flag for a in export_args):
            p.error(f"{flag} after `--` is set by this script per shard; drop it")
    if args.tasks < 1:
        p.error(f"--tasks={args.tasks}: expected >= 1")
    return args, export_args


def main(argv: list[str] | None = None) -> None:
    args, export_args = parse(sys.argv[1:] if argv is None else argv)
    shards, merge = executors(args, [f"--repo_id={args.repo_id}", *export_args])
    if shards is not None:
        shards.run()
        failed = shards.get_incomplete_ranks(skip_completed=True)
        if failed:
            raise SystemExit(f"slurm_export: error: shard(s) {failed} of {args.tasks} failed; see the logs in "
                             f"{shards.logging_dir.path}, fix the cause and re-run the same command (finished "
                             "shards are skipped)")
    merge.run()


if __name__ == "__main__":
    main()
