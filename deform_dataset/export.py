"""`deform-export`: simulate grip episodes and write them as LeRobot datasets.

Writes, all at once and only when everything succeeded:
  <root>/                 grip-level dataset (one frame per grip boundary) + particles/ + README.md
  <root>_frames/          control-rate dataset (every env step) of the same episodes
Work happens in a hidden staging folder beside <root>; simulated episodes are cached there,
so re-running the same command after an interruption resumes instead of starting over.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from deform_dataset.cli import parse, run_main
from deform_dataset.config import EpisodeConfig, GripConfig, RenderConfig, SimConfig
from deform_dataset.distributed import RayArgs, check_executor, select_episodes
from deform_dataset.terminal import chatter_to

TASK = "squeeze the plasticine cube"
IMAGE_KEY = "observation.images.top"
SIM_META = "meta/deform_sim.json"  # the simulator configuration, read back by deform-eval
CARD_TEMPLATE = Path(__file__).resolve().parent.parent / "cards" / "dataset_card.md"


@dataclass
class ExportConfig:
    root: Path = Path("outputs/datasets/plasticine_grips")
    repo_id: str = "local/plasticine_grips"
    episodes: int = 60
    val_episodes: int = 10  # the last ones
    grips: int = 3
    seed: int = 0  # episode i uses seed + i
    workers: int | None = None  # simulation processes (None: one per CPU, see resolved_workers); any count gives the same bytes
    executor: str = "local"  # "local": --workers processes; "ray": one Ray task per episode (same bytes)
    ray: RayArgs = field(default_factory=RayArgs)
    episode_range: str | None = None  # "a:b": write only episodes a..b-1, a shard for deform-merge
    shard: str | None = None  # "i/n": shard i of n equal shards (the matching --episode_range)
    overwrite: bool = False
    frames: bool = True  # also write the control-rate dataset <root>_frames
    vcodec: str = "libsvtav1"  # LeRobot's default (AV1); "h264" also works
    sim: SimConfig = field(default_factory=SimConfig)
    grip: GripConfig = field(default_factory=GripConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)

    @property
    def frames_root(self) -> Path:
        return self.root.with_name(self.root.name + "_frames")

    @property
    def frames_per_episode(self) -> int:
        """Control-rate frames of one episode: the start, then one per control step."""
        return self.grips * self.grip.steps + 1

    @property
    def staging(self) -> Path:
        return self.root.with_name(f".{self.root.name}.staging")

    def validate(self) -> None:
        self.sim.validate()
        self.grip.validate(self.sim)
        if self.episodes < 1:
            raise ValueError(f"--episodes={self.episodes}: expected >= 1")
        if not 0 <= self.val_episodes < self.episodes:
            raise ValueError(f"--val_episodes={self.val_episodes}: expected in [0, episodes={self.episodes})")
        if self.grips < 1:
            raise ValueError(f"--grips={self.grips}: expected >= 1")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"--workers={self.workers}: expected >= 1 (or leave it out: one per CPU)")
        if self.render.out_size % 14:
            raise ValueError(f"--render.out_size={self.render.out_size}: expected a multiple of 14 (ViT patches)")
        check_executor(self.executor, self.ray)

    def resolved_workers(self, cpus: int | None = None) -> int:
        """--workers, or by default one simulation process per CPU (SimConfig.processes_for)."""
        return self.workers if self.workers is not None else self.sim.processes_for(cpus)

    def fingerprint(self) -> dict:
        """What determines the bytes of the episodes (not where they go or how many workers)."""
        d = dataclasses.asdict(self)
        for k in ("root", "repo_id", "workers", "overwrite", "episodes", "val_episodes", "frames", "vcodec",
                  "executor", "ray", "episode_range", "shard"):
            d.pop(k)
        d["sim"].pop("num_threads")
        d["sim"].pop("pin_threads")
        return json.loads(json.dumps(d, default=str))


def episode_file(folder: Path, episode: int) -> Path:
    """`folder/episode_000123.npz`: the staging cache's episodes and the dataset's `particles/` files."""
    return Path(folder) / f"episode_{episode:06d}.npz"


def splits(cfg: ExportConfig) -> dict[str, str]:
    n_train = cfg.episodes - cfg.val_episodes
    out = {"train": f"0:{n_train}"}
    if cfg.val_episodes:
        out["val"] = f"{n_train}:{cfg.episodes}"
    return out


def features(cfg: ExportConfig, action_names: list[str]) -> dict:
    from deform_dataset.episodes import STATE_NAMES

    s = cfg.render.out_size
    return {
        IMAGE_KEY: {"dtype": "video", "shape": (s, s, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
    }


# ---- simulation (one Taichi runtime per worker process) -------------------------------------
_SIM: tuple = (None, None)  # (the settings it was built for, the simulator)


def _simulate(args: tuple[ExportConfig, int, Path]) -> dict[str, float]:
    """Simulate one episode into the cache; returns its seconds of physics and of rendering."""
    global _SIM
    cfg, index, path = args
    start = time.perf_counter()
    from deform_dataset.episodes import simulate_episode
    from deform_dataset.sim import PlasticineSim

    # A process that exports twice (tests, notebooks) must not reuse a simulator built for other settings.
    settings = (cfg.sim, cfg.grip, cfg.render)
    if _SIM[0] != settings:
        _SIM = (settings, PlasticineSim(cfg.sim, cfg.grip, cfg.render))
    clock = {"render_s": 0.0}
    episode = simulate_episode(_SIM[1], cfg.seed + index, cfg.grips, cfg.render, where=f"episode {index}", clock=clock)
    physics_s = time.perf_counter() - start - clock["render_s"]  # includes building the simulator once
    tmp = path.with_suffix(".tmp.npz")
    try:
        np.savez(tmp, **episode.arrays())
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or Ctrl-C mid-write leaves no partial file
        raise
    os.replace(tmp, path)  # a cached episode is complete or absent
    return {"physics_s": physics_s, "render_s": clock["render_s"]}


def simulate_all(cfg: ExportConfig, cache: Path, on_episode: Callable[[], None] = lambda: None) -> dict[str, float]:
    """Simulate the episodes the cache lacks, calling on_episode (in this process) as each lands in
    the cache from a worker process or Ray. Returns the stage's wall time and, summed over the
    episodes simulated here (not over Ray's), the seconds of physics and of rendering."""
    start, spent = time.perf_counter(), {"physics_s": 0.0, "render_s": 0.0}
    todo = [i for i in range(cfg.episodes) if not episode_file(cache, i).exists()]
    if len(todo) < cfg.episodes:
        print(f"resuming: {cfg.episodes - len(todo)} of {cfg.episodes} episodes already simulated in {cache}", file=sys.stderr)
    jobs = [(cfg, i, episode_file(cache, i)) for i in todo]
    workers = None if cfg.executor == "ray" else min(cfg.resolved_workers(), len(jobs))  # 0: all cached
    bar = tqdm(total=len(jobs), desc="simulating episodes", unit="ep")

    def done(seconds: dict[str, float] | None = None) -> None:
        for k, v in (seconds or {}).items():
            spent[k] += v
        bar.update()
        if workers != 1:  # in this process's own simulator there is nothing to overlap with
            on_episode()

    if cfg.executor == "ray" and jobs:
        from deform_dataset.distributed import simulate_on_ray

        simulate_on_ray(cfg, jobs, done)
        spent = {"physics_s": None, "render_s": None}  # spent in Ray's workers, not measured here
    elif workers <= 1:
        for job in jobs:
            done(_simulate(job))
    else:
        # spawn: Taichi's runtime does not survive fork; each worker compiles once (offline cache).
        sim_cfg = dataclasses.replace(cfg.sim, num_threads=cfg.sim.num_threads or 1)
        jobs = [(dataclasses.replace(cfg, sim=sim_cfg), i, p) for _, i, p in jobs]
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        try:
            for future in as_completed([pool.submit(_simulate, job) for job in jobs]):
                done(future.result())
        except BrokenProcessPool as e:  # a killed worker (e.g. out of memory): an error, never a hang
            raise RuntimeError(f"a simulation worker process died ({e}); the episodes simulated so far stay in {cache}: "
                               "rerun the same command to go on, with fewer --workers if memory ran out") from e
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # on an error, the episodes under way still finish
    bar.close()
    return {"simulate_wall_s": time.perf_counter() - start, "workers": workers, **spent}


# ---- writing ------------------------------------------------------------------------------------
def check_no_dropped_frames(ds, root: Path, episode: int) -> None:
    """A video with fewer frames than the parquet rows would decode the wrong images for every later
    timestamp; LeRobot only logs such drops, so the export fails instead (nothing is installed)."""
    dropped = {k: n for k, n in ds.writer._streaming_encoder._dropped_frames.items() if n}
    if dropped:
        raise RuntimeError(f"{root}: episode {episode}: LeRobot's video encoder dropped frames {dropped} "
                           "(its queue was full); the export was stopped so no dataset with missing video frames "
                           "is installed. Run the same command again (simulated episodes are kept)")


class EpisodeWriter:
    """The grip-level dataset of the cached episodes (and the control-rate one, unless frames_root
    is None), written in episode order as episodes land in the cache (write_ready), so that
    LeRobot's video encoding of the first episodes overlaps the simulation of the later ones;
    finish() writes the rest and completes both datasets."""

    def __init__(self, cfg: ExportConfig, cache: Path, grip_root: Path, frames_root: Path | None):
        from lerobot.configs.video import RGBEncoderConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        # Imported here, not at the top: episodes imports Taichi, whose runtime thread once aborted
        # `deform-export --verify` (files only) at exit.
        from deform_dataset.episodes import ACTION_NAMES, STATE_NAMES

        self.cfg, self.cache, self.grip_root, self.frames_root = cfg, cache, grip_root, frames_root
        encoder = RGBEncoderConfig(vcodec=cfg.vcodec)
        # LeRobot's streaming encoder drops a frame when its queue (30 by default) stays full for 0.1 s,
        # as on a loaded machine; room for a whole episode makes add_frame never wait that long.
        queue = cfg.frames_per_episode + 1  # + LeRobot's end-of-episode sentinel
        self.grip_ds = LeRobotDataset.create(cfg.repo_id, fps=cfg.episode.grip_fps, features=features(cfg, ACTION_NAMES),
                                             root=grip_root, robot_type="two_finger_gripper", rgb_encoder=encoder,
                                             streaming_encoding=True, encoder_queue_maxsize=queue)
        self.frames_ds = None
        if frames_root is not None:
            self.frames_ds = LeRobotDataset.create(cfg.repo_id + "_frames", fps=cfg.episode.fps,
                                                   features=features(cfg, STATE_NAMES), root=frames_root,
                                                   robot_type="two_finger_gripper", rgb_encoder=encoder,
                                                   streaming_encoding=True, encoder_queue_maxsize=queue)
        (grip_root / "particles").mkdir()
        self.written, self.n_frames, self.encode_s = 0, 0, 0.0
        self.bar = tqdm(total=cfg.episodes, desc="writing LeRobot datasets", unit="ep")

    def write_ready(self) -> None:
        """Write the next episodes, as far as the cache holds them without a gap."""
        while self.written < self.cfg.episodes and episode_file(self.cache, self.written).exists():
            self.write(self.written)
            self.written += 1
            self.bar.update()

    def write(self, i: int) -> None:
        from deform_dataset.episodes import Episode

        with np.load(episode_file(self.cache, i)) as a:
            ep = Episode.from_arrays(a)
        # LeRobot encodes the video in its own threads while frames are added; save_episode waits
        # for them, so this is the encoding (plus the episode's parquet rows, small beside it).
        t = time.perf_counter()
        for img, state, action in zip(ep.grip_images, ep.grip_states, ep.grip_level_actions):
            self.grip_ds.add_frame({IMAGE_KEY: img, "observation.state": state, "action": action, "task": TASK})
        self.grip_ds.save_episode()
        check_no_dropped_frames(self.grip_ds, self.grip_root, i)
        if self.frames_ds is not None:
            for img, state, action in zip(ep.frame_images, ep.frame_states, ep.frame_actions):
                self.frames_ds.add_frame({IMAGE_KEY: img, "observation.state": state, "action": action, "task": TASK})
            self.frames_ds.save_episode()
            check_no_dropped_frames(self.frames_ds, self.frames_root, i)
            self.n_frames += len(ep.frame_images)
        self.encode_s += time.perf_counter() - t
        np.savez(episode_file(self.grip_root / "particles", i), positions=ep.particles, actions=ep.grip_actions)

    def abandon(self) -> None:
        """After a failure: stop the encoders and close the files now, before the folders are
        removed (LeRobot's finalizers would otherwise write their metadata into them at exit)."""
        self.bar.close()
        for ds in (self.grip_ds, self.frames_ds):
            if ds is not None:
                with contextlib.suppress(Exception):
                    ds.writer.cancel_pending_videos()
                    ds.finalize()

    def finish(self) -> dict:
        """Write the remaining episodes (all must be in the cache) and complete both datasets;
        its write_s is this call's time besides encoding."""
        start, encoded_before = time.perf_counter(), self.encode_s
        self.write_ready()
        self.bar.close()
        if self.written < self.cfg.episodes:
            raise RuntimeError(f"{self.cache}: episode {self.written} of {self.cfg.episodes} is missing; "
                               "re-run the same command to simulate it")
        cfg = self.cfg
        for ds, root in ((self.grip_ds, self.grip_root), (self.frames_ds, self.frames_root)):
            if ds is None:
                continue
            ds.finalize()
            info_path = root / "meta" / "info.json"
            info = json.loads(info_path.read_text())
            info["splits"] = splits(cfg)
            info_path.write_text(json.dumps(info, indent=4))
        from deform_dataset.render import camera_geometry

        sim_meta = {"export": cfg.fingerprint(), "camera": camera_geometry(cfg.render), "episodes": cfg.episodes,
                    "splits": splits(cfg), "dt": cfg.sim.resolved_dt, "dt_limit": cfg.sim.dt_limit}
        (self.grip_root / SIM_META).write_text(json.dumps(sim_meta, indent=2))
        return {"grip_frames": cfg.episodes * (cfg.grips + 1), "control_frames": self.n_frames,
                "encode_s": self.encode_s,
                "write_s": time.perf_counter() - start - (self.encode_s - encoded_before)}


def write_datasets(cfg: ExportConfig, cache: Path, grip_root: Path, frames_root: Path | None) -> dict:
    """Both datasets of episodes already in the cache (deform-collect, deform-augment)."""
    writer = EpisodeWriter(cfg, cache, grip_root, frames_root)
    try:
        return writer.finish()
    except BaseException:
        writer.abandon()  # closed before the caller removes the folders
        raise


def write_card(cfg: ExportConfig, root: Path, counts: dict, command: str) -> None:
    from deform_dataset.card import fill_dataset_card

    (root / "README.md").write_text(fill_dataset_card(CARD_TEMPLATE.read_text(), cfg, counts, command, splits(cfg)))


# ---- disk space ---------------------------------------------------------------------------------
def bytes_needed(cfg: ExportConfig, episodes_to_simulate: int) -> int:
    """About what the export still writes: the uncompressed episode cache (control-rate images
    dominate) plus the particle sidecar; the videos are small. 10% of slack."""
    frames = cfg.frames_per_episode
    image = cfg.render.out_size ** 2 * 3
    particles = (cfg.grips + 1) * cfg.sim.n_particles * 3 * 4
    cache = frames * (image + 5 * 4) + particles
    return int(1.1 * (episodes_to_simulate * cache + cfg.episodes * (particles + (cfg.grips + 1) * image)))


def disk_full(cfg: ExportConfig, folder: Path, todo: int) -> OSError:
    free = shutil.disk_usage(folder).free
    return OSError(f"--root={cfg.root}: not enough disk space in {folder}: the export needs about "
                   f"{bytes_needed(cfg, todo) / 1e9:.2f} GB, {free / 1e9:.2f} GB free; free some space "
                   "and re-run the same command (simulated episodes are kept)")


def _existing_parent(path: Path) -> Path:
    path = path.absolute()
    while not path.exists():
        path = path.parent
    return path


# ---- the command ------------------------------------------------------------------------------
def check_target(path: Path, overwrite: bool, flag_hint: str) -> None:
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{flag_hint}={path} exists and is not a folder")
    if path.exists() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"{flag_hint}={path} exists and is not empty; pass --overwrite=true to replace it")


def export(cfg: ExportConfig, command: str = "deform-export") -> dict:
    """Simulate and write both datasets; returns a summary. Nothing appears at root until done."""
    cfg.validate()
    cfg = select_episodes(cfg)  # --episode_range / --shard: those episodes as a dataset of their own
    cfg.root = Path(cfg.root)
    check_target(cfg.root, cfg.overwrite, "--root")
    # Checked with --frames=false too: an older control-rate sibling would sit beside the new export
    # looking like part of it; with --overwrite=true it is removed when the new export is installed.
    check_target(cfg.frames_root, cfg.overwrite, "--root (its control-rate sibling)")
    cached = len(list((cfg.staging / "episodes").glob("episode_*.npz"))) if cfg.staging.is_dir() else 0
    if shutil.disk_usage(_existing_parent(cfg.staging)).free < bytes_needed(cfg, max(cfg.episodes - cached, 0)):
        raise disk_full(cfg, _existing_parent(cfg.staging), cfg.episodes - cached)
    start = time.time()
    staging = cfg.staging
    try:
        staging.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PermissionError(f"--root={cfg.root}: cannot create {staging} ({e.strerror}); choose a writable folder") from e
    if not os.access(staging, os.W_OK):
        raise PermissionError(f"--root={cfg.root}: {staging.parent} is not writable; choose a writable folder")
    fingerprint_path, cache = staging / "fingerprint.json", staging / "episodes"
    fingerprint = json.dumps(cfg.fingerprint(), sort_keys=True)
    if fingerprint_path.exists() and fingerprint_path.read_text() != fingerprint:
        print(f"discarding {staging}: it was made with another configuration")
        shutil.rmtree(staging)
        staging.mkdir(parents=True)
    fingerprint_path.write_text(fingerprint)
    cache.mkdir(exist_ok=True)
    grip_out, frames_out, writer = staging / "grip", staging / "frames", None
    try:
        # Library chatter (SVT-AV1, FFmpeg, Taichi, HF datasets) goes to a log kept with the staging
        # folder on failure; the terminal shows one progress bar per stage.
        with chatter_to(staging / "export.log"):
            for stale in (grip_out, frames_out):  # a previous write that did not finish: redo it
                if stale.exists():
                    shutil.rmtree(stale)
            writer = EpisodeWriter(cfg, cache, grip_out, frames_out if cfg.frames else None)
            simulated = simulate_all(cfg, cache, on_episode=writer.write_ready)
            encoded_meanwhile = writer.encode_s
            counts = writer.finish()
            write_card(cfg, grip_out, counts, command)
    except BaseException as e:
        if writer is not None:
            writer.abandon()
        for partial in (grip_out, frames_out):  # half-written datasets: redone on the next run anyway
            shutil.rmtree(partial, ignore_errors=True)
        # pyarrow and the video encoder report a full disk in their own words, without errno.
        if getattr(e, "errno", None) == errno.ENOSPC or "No space left on device" in str(e):
            todo = cfg.episodes - len(list(cache.glob("episode_*.npz")))
            raise disk_full(cfg, staging, todo) from e
        raise

    # Install: the frames dataset first, the grip-level dataset (the one training reads) last.
    for out, target in ((frames_out, cfg.frames_root), (grip_out, cfg.root)):
        if not out.exists():
            if target == cfg.frames_root and target.exists():  # --frames=false: the older one is stale
                shutil.rmtree(target)
            continue
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(out, target)
    shutil.rmtree(staging)
    summary = {"root": str(cfg.root), "frames_root": str(cfg.frames_root) if cfg.frames else None,
               "episodes": cfg.episodes, "grip_frames": counts["grip_frames"], "control_frames": counts["control_frames"],
               "wall_time_s": round(time.time() - start, 1),
               "stages_s": {**simulated, "encode_s": counts["encode_s"], "encode_in_simulate_s": encoded_meanwhile,
                            "write_s": counts["write_s"]}}
    return summary


def stage_line(stages: dict) -> str:
    """Where the time went: the simulation stage's wall time and, summed over its workers, their
    physics and rendering seconds; the video encoding (part of it while the workers simulated)
    and the rest of the writing after them."""
    line = f"simulate {stages['simulate_wall_s']:.0f} s"
    if stages.get("workers"):
        line += f" on {stages['workers']} worker{'s' if stages['workers'] > 1 else ''}"
    if stages.get("physics_s") is not None:
        line += f" (summed over workers: physics {stages['physics_s']:.0f} s, render {stages['render_s']:.0f} s)"
    line += f"; encode {stages['encode_s']:.0f} s"
    if stages.get("encode_in_simulate_s"):
        line += f" ({stages['encode_in_simulate_s']:.0f} s of it within the simulation stage)"
    return line + f"; write {stages['write_s']:.0f} s"


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    run_main("deform-export", _main, sys.argv[1:])


def _main(argv: list[str]) -> None:
    if argv and (argv[0] == "--verify" or argv[0].startswith("--verify=")):
        from deform_dataset.verify import verify_cli

        return verify_cli(argv)
    cfg = parse(ExportConfig, argv)
    command = " ".join(["deform-export", *argv])
    summary = export(cfg, command)
    print(f"\nexported {summary['episodes']} episodes in {summary['wall_time_s']} s")
    print("  " + stage_line(summary["stages_s"]))
    print(f"  grip-level dataset:   {summary['root']} ({summary['grip_frames']} frames)")
    if summary["frames_root"]:
        print(f"  control-rate dataset: {summary['frames_root']} ({summary['control_frames']} frames)")
    print(f"  particles:            {summary['root']}/particles/episode_XXXXXX.npz")
    viz = Path(f"{summary['root']}_viz") / f"{cfg.repo_id.replace('/', '_')}_episode_0.rrd"
    print(f"look at it (with .venv/bin on PATH): lerobot-dataset-viz --repo-id {cfg.repo_id} --root {summary['root']} "
          f"--episode-index 0 --save 1 --output-dir {viz.parent} && rerun --bind 127.0.0.1 {viz}")


if __name__ == "__main__":
    main()
