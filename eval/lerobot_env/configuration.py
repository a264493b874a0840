"""LeRobot EnvConfig for the plasticine goal-reaching env (`--env.type=deform_grip`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from eval.goals import GOAL_DEFAULTS
from eval.lerobot_env.env import DEFAULT_SUCCESS_THRESHOLD


@EnvConfig.register_subclass("deform_grip")
@dataclass
class DeformGripEnvConfig(EnvConfig):
    task: str | None = "DeformGrip-v0"
    fps: int = 1  # one grip per step, as in the grip-level dataset
    episode_length: int = 3  # grips per episode (the planner's horizon in the paper)
    goals_path: str | None = None  # a deform-eval goal set; None: make the default held-out goals
    goals_num: int = GOAL_DEFAULTS["num"]
    goals_min_grips: int = GOAL_DEFAULTS["min_grips"]
    goals_max_grips: int = GOAL_DEFAULTS["max_grips"]
    settings_path: str | None = None  # a checkpoint (its deform_sim.json) or a dataset root: the simulator settings
    n_particles: int | None = None  # simulator overrides (None: from the goal set / dataset / defaults)
    grid_size: int | None = None
    success_threshold: float = DEFAULT_SUCCESS_THRESHOLD  # mean-L2 Chamfer, metres
    image_size: int = 224  # must equal the goal set's / dataset's render.out_size
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "pixels/top": f"{OBS_IMAGES}.top",
            "pixels/goal": f"{OBS_IMAGES}.goal",
        }
    )

    def __post_init__(self):
        s = self.image_size
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
            "pixels/top": PolicyFeature(type=FeatureType.VISUAL, shape=(s, s, 3)),
            "pixels/goal": PolicyFeature(type=FeatureType.VISUAL, shape=(s, s, 3)),
        }

    @property
    def package_name(self) -> str:
        return "eval.lerobot_env"  # imported if the gym id is not registered yet

    @property
    def gym_id(self) -> str:
        return f"gym_deform_grip/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "goals_path": self.goals_path,
            "settings_path": self.settings_path,
            "sim_overrides": {"n_particles": self.n_particles, "grid_size": self.grid_size},
            "goals_num": self.goals_num,
            "goals_min_grips": self.goals_min_grips,
            "goals_max_grips": self.goals_max_grips,
            "success_threshold": self.success_threshold,
            "max_episode_steps": self.episode_length,
        }
