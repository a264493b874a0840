"""Goal sets: out-of-distribution goal shapes saved so every evaluation can reuse the same ones.

A goal is the cube after `n` grips drawn from the training distribution with
`min_grips <= n <= max_grips` (more grips than a training episode's 3, hence out of
distribution), seeded with held-out seeds: goal k uses seed GOAL_SEED_BASE + k, far from the
training export's seeds (`--seed` + episode index, i.e. 0..E-1 by default).

On disk, a folder:
    goals.json        format version, seeds, grip counts, and the sim/grip/render configs
    goal_{k}.npz      image_224 (224,224,3) u8, image_512 (512,512,3) u8, particles (N,3) f32,
                      actions (n,4) f64 (the grips that made it, exactly), seed ()
A goal set made with another particle count, grid, material, gripper or camera than the
evaluation's simulator is refused: Chamfer distances and images would not be comparable.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.cards import default_mode

FORMAT_VERSION = 1
GOAL_SEED_BASE = 1_000_000
IN_HORIZON_SEED_BASE = 3_000_000
COLLECT_SEED_BASE = 500_000  # on-policy collection goals (deform-collect): never an evaluation seed


@dataclass(frozen=True)
class GoalSuite:
    """A family of goals: `min_grips..max_grips` grips from the training distribution, seeds from `seed_base`.

    - in_horizon: exactly `horizon` grips, so a plan of `horizon` grips can reach Chamfer 0 (the replay
      baseline proves it): the ratio to no-op measures the world model and the search, nothing else.
    - ood: the paper's goals, 4-6 grips, more than any training episode (3): shapes the data never held.
    Seed ranges are disjoint: training episodes 0..E-1 (E < 500,000), collection 500,000-999,999,
    ood 1,000,000-1,999,999, in_horizon 3,000,000-3,999,999 (the random baseline: 2,000,000 + 1000 x goal seed)."""

    name: str
    min_grips: int
    max_grips: int
    seed_base: int


SUITE_NAMES = ("in_horizon", "ood")


def goal_suite(name: str, horizon: int) -> GoalSuite:
    if name == "ood":
        return GoalSuite("ood", 4, 6, GOAL_SEED_BASE)
    if name == "in_horizon":
        return GoalSuite("in_horizon", horizon, horizon, IN_HORIZON_SEED_BASE)
    raise ValueError(f"--goals.suite={name!r}: expected one of {SUITE_NAMES} or 'both'")
# The default goal set of deform-eval and the lerobot-eval env: training episodes have 3 grips,
# so 4-6 grips make the goals out of distribution.
GOAL_DEFAULTS = {"num": 5, "min_grips": 4, "max_grips": 6, "seed_base": GOAL_SEED_BASE}
# Fields that do not change the simulated outcome or the images beyond float32 rounding (arch and
# p2g_blocks reorder float sums): never a reason to refuse.
IGNORED_SIM_FIELDS = {"arch", "num_threads", "pin_threads", "p2g_blocks"}


@dataclass
class Goal:
    index: int
    seed: int
    image_224: np.ndarray  # (224, 224, 3) uint8
    image_512: np.ndarray  # (512, 512, 3) uint8
    particles: np.ndarray  # (N, 3) float32, world frame
    actions: np.ndarray  # (n_grips, 4) float64, the grips that made this goal


@dataclass
class GoalSet:
    goals: list[Goal]
    sim: dict  # dataclasses.asdict(SimConfig) of the simulator that made the goals
    grip: dict
    render: dict
    min_grips: int
    max_grips: int
    seed_base: int = GOAL_SEED_BASE

    def __len__(self) -> int:
        return len(self.goals)

    @property
    def n_particles(self) -> int:
        return int(self.goals[0].particles.shape[0])

    def save(self, folder: str | Path) -> Path:
        """Write the set to `folder` atomically: a temp folder beside it, renamed when complete."""
        folder = Path(folder)
        if folder.exists():
            raise FileExistsError(f"goal set folder {folder} already exists: pass it as --goals.path to reuse it")
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
        os.chmod(tmp, default_mode(directory=True))
        for g in self.goals:
            np.savez_compressed(
                tmp / f"goal_{g.index}.npz",
                image_224=g.image_224,
                image_512=g.image_512,
                particles=g.particles.astype(np.float32),
                actions=g.actions.astype(np.float64),  # exact: replaying them must reproduce the goal
                seed=np.int64(g.seed),
            )
        meta = {
            "format_version": FORMAT_VERSION,
            "num_goals": len(self.goals),
            "seed_base": self.seed_base,
            "seeds": [g.seed for g in self.goals],
            "num_grips": [int(len(g.actions)) for g in self.goals],
            "min_grips": self.min_grips,
            "max_grips": self.max_grips,
            "n_particles": self.n_particles,
            "sim": self.sim,
            "grip": self.grip,
            "render": self.render,
        }
        (tmp / "goals.json").write_text(json.dumps(meta, indent=2))
        os.replace(tmp, folder)
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> GoalSet:
        folder = Path(folder)
        meta_path = folder / "goals.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path}: no goal set here (expected goals.json and goal_<k>.npz files)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{meta_path}: format_version={meta.get('format_version')!r}, expected {FORMAT_VERSION}"
            )
        goals = []
        for k, seed in enumerate(meta["seeds"]):
            path = folder / f"goal_{k}.npz"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing (goals.json lists {meta['num_goals']} goals)")
            try:
                with np.load(path) as z:
                    g = Goal(k, int(z["seed"]), z["image_224"], z["image_512"], z["particles"], z["actions"])
            except Exception as e:  # noqa: BLE001 - zipfile, pickle, OSError, KeyError: all a broken file
                raise ValueError(f"{path}: not a readable goal file ({type(e).__name__}: {e}); expected a .npz with "
                                 "seed, image_224, image_512, particles, actions. Make a new goal set "
                                 "(omit --goals.path)") from None
            if g.seed != seed:
                raise ValueError(f"{path}: seed={g.seed}, but goals.json says {seed}")
            if g.particles.shape != (meta["n_particles"], 3):
                raise ValueError(
                    f"{path}: particles shape {g.particles.shape}, expected ({meta['n_particles']}, 3) from goals.json"
                )
            out = int(meta["render"].get("out_size", 224))
            if g.image_224.shape != (out, out, 3) or g.image_224.dtype != np.uint8:
                raise ValueError(
                    f"{path}: image_224 is {g.image_224.shape} {g.image_224.dtype}, expected ({out}, {out}, 3) uint8"
                )
            goals.append(g)
        return cls(goals, meta["sim"], meta["grip"], meta["render"], meta["min_grips"], meta["max_grips"],
                   meta.get("seed_base", GOAL_SEED_BASE))

    def check_compatible(self, sim_cfg, grip_cfg, render_cfg, where: str) -> None:
        """Refuse a goal set made with a different simulator, gripper or camera: the metrics would not compare."""
        from deform_dataset.config import GripConfig, RenderConfig, SimConfig, config_from_dict

        problems = []
        for part, cls, stored, current in (("sim", SimConfig, self.sim, sim_cfg), ("grip", GripConfig, self.grip, grip_cfg),
                                           ("render", RenderConfig, self.render, render_cfg)):
            # through the dataclass: a field added since the set was made counts with its default
            stored, current = (plain_dict(config_from_dict(cls, plain_dict(c), f"{where}: {part}")) for c in (stored, current))
            problems += config_diff(part, stored, current, IGNORED_SIM_FIELDS if part == "sim" else set())
        if problems:
            raise ValueError(
                f"goal set {where} was made with another simulator than the one evaluating: "
                + "; ".join(problems)
                + ". Make a new goal set (omit --goals.path) or evaluate with the goal set's settings."
            )


def plain_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg))


def config_diff(prefix: str, stored: dict, current: dict, ignored: set, path: str = "") -> list[str]:
    out = []
    for key in sorted(set(stored) | set(current)):
        if key in ignored:
            continue
        name = f"{prefix}.{path}{key}"
        a, b = stored.get(key, "<absent>"), current.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(prefix, a, b, set(), f"{path}{key}.")
        elif a != b and not (isinstance(a, float | int) and isinstance(b, float | int) and np.isclose(a, b, rtol=1e-9, atol=0)):
            out.append(f"{name}: goal set has {a!r}, evaluation has {b!r}")
    return out


def make_goal_set(sim, sim_cfg, grip_cfg, render_cfg, num: int, min_grips: int, max_grips: int,
                  seed_base: int = GOAL_SEED_BASE, progress=None, executor=None) -> GoalSet:
    """Simulate `num` goals: goal k = sample_grip(rng(seed_base + k)) applied n_k times to the cube,
    in `executor` (eval/executors.py: worker processes) or else in `sim`."""
    from deform_dataset.episodes import sample_grip
    from deform_dataset.render import downsample
    from eval.rollout import GripExecutor

    if num < 1:
        raise ValueError(f"goals.num={num}: expected >= 1")
    if not 1 <= min_grips <= max_grips:
        raise ValueError(f"goals.min_grips={min_grips}, goals.max_grips={max_grips}: expected 1 <= min <= max")
    jobs = []
    for k in range(num):
        rng = np.random.default_rng(seed_base + k)
        n = int(rng.integers(min_grips, max_grips + 1))
        jobs.append((np.stack([action_array(sample_grip(rng, grip_cfg)) for _ in range(n)]), f"goal {k} (seed {seed_base + k})"))
    executor = executor or GripExecutor(sim, render_cfg.out_size)
    goals = []
    for k, ((actions, _), (img512, particles)) in enumerate(zip(jobs, executor.imap(goal_state, jobs))):
        goals.append(Goal(k, seed_base + k, downsample(img512, render_cfg.out_size), img512, particles, actions))
        if progress is not None:
            progress(k)
    return GoalSet(goals, plain_dict(sim_cfg), plain_dict(grip_cfg), plain_dict(render_cfg), min_grips, max_grips, seed_base)


def goal_state(executor, actions: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The cube after `actions` from the start: its full-size render and its particles (float32)."""
    sim = executor.sim
    sim.reset()
    for j, a in enumerate(actions):
        sim.grip(a, where=f"{where} grip {j + 1}")
    return sim.render(), sim.particles().astype(np.float32)


def action_array(action) -> np.ndarray:
    """GripAction (x, y, z, r) or anything array-like -> (4,) float64 (float32 would round r = +-pi/2
    just outside the workspace)."""
    if dataclasses.is_dataclass(action):
        return np.array([action.x, action.y, action.z, action.r], np.float64)
    return np.asarray(action, np.float64).reshape(4)
