"""gymnasium env: reach a goal shape by gripping plasticine, one grip per step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from eval.goals import GOAL_DEFAULTS

GYM_ID = "gym_deform_grip/DeformGrip-v0"
# Mean-L2 Chamfer (sum of the two directional means, metres) under which a goal counts as reached.
# Measured on the default goal set (5 goals of 4-6 grips, 10k particles, sticky floor): the
# untouched cube is 0.023 +- 0.004 from the goals (min 0.0155), random grips 0.026 +- 0.004.
# 0.015 is below every no-op distance: reaching it takes grips that shape the cube like the goal.
DEFAULT_SUCCESS_THRESHOLD = 0.015


class DeformGripEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(self, goals_path: str | None = None, settings_path: str | None = None,
                 sim_overrides: dict | None = None, goals_num: int = GOAL_DEFAULTS["num"],
                 goals_min_grips: int = GOAL_DEFAULTS["min_grips"],
                 goals_max_grips: int = GOAL_DEFAULTS["max_grips"], success_threshold: float = DEFAULT_SUCCESS_THRESHOLD,
                 max_episode_steps: int = 3, render_mode: str = "rgb_array"):
        from eval.goals import GoalSet
        from eval.settings import load_settings
        from policies.deform_wm.simulator_meta import read_simulator_meta

        self.goal_set = GoalSet.load(goals_path) if goals_path else None
        metas = []
        if settings_path:
            meta = read_simulator_meta(settings_path)
            if meta is None:
                raise FileNotFoundError(f"env.settings_path={settings_path}: no deform_sim.json there "
                                        f"(expected a checkpoint folder or a dataset root)")
            metas = [meta]
        given = {k: v for k, v in (sim_overrides or {}).items() if v is not None}
        settings = load_settings(metas, self.goal_set, str(goals_path), {"sim": given},
                                 flag=lambda dotted: f"--env.{dotted.split('.')[-1]}")
        self.sim_cfg, self.grip_cfg, self.render_cfg = settings.sim, settings.grip, settings.render
        self.goal_spec = (goals_num, goals_min_grips, goals_max_grips)
        self.success_threshold = float(success_threshold)
        self._max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.task = "DeformGrip-v0"
        self.task_description = "squeeze the plasticine cube into the goal shape"
        s = self.render_cfg.out_size
        lo = np.array([r[0] for r in self.grip_cfg.ranges.values()], np.float32)
        hi = np.array([r[1] for r in self.grip_cfg.ranges.values()], np.float32)
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float32)
        img = gym.spaces.Box(0, 255, (s, s, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({"top": img, "goal": img}),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (5,), dtype=np.float32),
        })
        self.sim = None
        self.goal = None
        self._steps = 0
        self._image = None

    def _ensure_sim(self) -> None:
        if self.sim is not None:
            return
        from deform_dataset.sim import PlasticineSim

        from eval.goals import make_goal_set
        from eval.rollout import GripExecutor

        self.sim = PlasticineSim(self.sim_cfg, self.grip_cfg, self.render_cfg)
        self.executor = GripExecutor(self.sim, self.render_cfg.out_size)
        if self.goal_set is None:  # no saved set: make the default held-out goals once
            n, lo, hi = self.goal_spec
            self.goal_set = make_goal_set(self.sim, self.sim_cfg, self.grip_cfg, self.render_cfg, n, lo, hi)

    def _obs(self) -> dict:
        return {"pixels": {"top": self._image, "goal": self.goal.image_224},
                "agent_pos": self.sim.gripper_state().astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._ensure_sim()
        # Episode seed -> goal: lerobot-eval seeds episode i with start_seed + i, so consecutive
        # episodes walk through the goal set.
        k = (seed if seed is not None else int(self.np_random.integers(1 << 30))) % len(self.goal_set)
        self.goal = self.goal_set.goals[k]
        self._rollout = self.executor.start()
        self._image, self._steps = self._rollout.start_image, 0
        return self._obs(), {"goal_index": k, "is_success": False, **self._metrics()}

    def step(self, action):
        rec = self.executor.grip(self._rollout, action,
                                 where=f"lerobot env, goal {self.goal.index}, grip {self._steps + 1}")
        self._image, self._steps = rec.image, self._steps + 1
        metrics = self._metrics()
        success = metrics["chamfer_l2"] < self.success_threshold
        truncated = self._steps >= self._max_episode_steps and not success
        info = {"is_success": bool(success), "goal_index": self.goal.index, **metrics}
        return self._obs(), -float(metrics["chamfer_l2"]), bool(success), bool(truncated), info

    def _metrics(self) -> dict:
        from eval.rollout import state_metrics

        image, particles = self._rollout.states[-1]
        return state_metrics(image, particles, self.goal)

    def render(self) -> np.ndarray:
        """Current top-down image beside the goal image (what lerobot-eval writes into its videos)."""
        return np.concatenate([self._image, self.goal.image_224], axis=1)

    def close(self) -> None:
        self.sim = None


def register() -> None:
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="eval.lerobot_env.env:DeformGripEnv")
