"""The plasticine simulator as a goal-conditioned LeRobot env plugin.

    lerobot-eval --env.discover_packages_path=eval.lerobot_env --env.type=deform_grip \\
        --env.goals_path=outputs/eval/goals --policy.path=CKPT --policy.device=cpu \\
        --eval.n_episodes=5 --eval.batch_size=1

Importing this package registers the gym id `gym_deform_grip/DeformGrip-v0` and the env config
type `deform_grip` (lerobot's load_plugin imports the package and every submodule).
One env step is one grip. Observations: {"pixels": {"top", "goal"}, "agent_pos"}, which
lerobot-eval turns into observation.images.top, observation.images.goal and observation.state.
Success: Chamfer distance (mean-L2 form, see eval.metrics) to the goal below
`success_threshold` (default 0.015 m), checked after every grip.
"""

from eval.lerobot_env.configuration import DeformGripEnvConfig  # noqa: F401  (registers "deform_grip")
from eval.lerobot_env.env import GYM_ID, DeformGripEnv, register  # noqa: F401

register()
