"""The simulator as a goal-conditioned LeRobot env: the gym env itself, and a real lerobot-eval run."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.eval_fixtures import make_tiny_checkpoint, shared_goal_set

from eval.lerobot_env.env import DEFAULT_SUCCESS_THRESHOLD


@pytest.fixture(scope="module")
def goals(tmp_path_factory):
    return shared_goal_set(tmp_path_factory)


def test_plugin_registers_env_and_config():
    import gymnasium as gym
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import env_to_policy_features

    import eval.lerobot_env as plugin

    assert plugin.GYM_ID in gym.registry
    cfg = EnvConfig.get_choice_class("deform_grip")()
    feats = env_to_policy_features(cfg)
    assert feats["observation.images.top"].shape == (3, 224, 224)
    assert feats["observation.images.goal"].shape == (3, 224, 224)
    assert feats["action"].shape == (4,) and feats["observation.state"].shape == (5,)
    assert cfg.gym_kwargs["max_episode_steps"] == 3


def test_env_reset_step_success(goals):
    from eval.lerobot_env.env import DeformGripEnv

    folder, gs = goals
    env = DeformGripEnv(goals_path=str(folder), max_episode_steps=len(gs.goals[1].actions), success_threshold=0.02)
    obs, info = env.reset(seed=1)  # seed -> goal 1
    assert info["goal_index"] == 1 and not info["is_success"]
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs["pixels"]["goal"], gs.goals[1].image_224)
    # Replaying the goal's own grips reaches it exactly: success on the last grip, not before.
    for j, a in enumerate(gs.goals[1].actions):
        obs, reward, terminated, truncated, info = env.step(a)
        last = j == len(gs.goals[1].actions) - 1
        assert info["is_success"] == terminated == last and not truncated
    assert reward == pytest.approx(0.0, abs=1e-9) and info["chamfer_l2"] < 1e-9
    assert env.render().shape == (224, 448, 3)
    # A grip that does not reach the goal within the budget: truncated, not successful.
    env.reset(seed=0)
    env._max_episode_steps = 1
    env.success_threshold = 1e-3  # one shallow grip cannot come this close to a 4-6 grip goal
    for j in range(env._max_episode_steps):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.1, 0.0], np.float32))
    assert truncated and not terminated and not info["is_success"]
    assert reward == pytest.approx(-info["chamfer_l2"]) and info["chamfer_l2"] > 1e-3


def test_env_refuses_mismatching_goal_set(goals):
    from eval.lerobot_env.env import DeformGripEnv

    folder, _ = goals
    with pytest.raises(ValueError, match="sim.n_particles: goal set has 1000, evaluation has 1500"):
        DeformGripEnv(goals_path=str(folder), sim_overrides={"n_particles": 1500})


@pytest.mark.slow
def test_lerobot_eval_runs_the_policy(goals, tmp_path):
    folder, _ = goals
    ckpt = make_tiny_checkpoint(tmp_path / "run")
    out = tmp_path / "lerobot_eval"
    exe = Path(sys.executable).with_name("lerobot-eval")
    cmd = [str(exe), "--env.discover_packages_path=eval.lerobot_env", "--discover_packages_path=policies.deform_wm",
           "--env.type=deform_grip", f"--env.goals_path={folder}", "--env.episode_length=2",
           f"--policy.path={ckpt}", "--policy.device=cpu", "--eval.n_episodes=2", "--eval.batch_size=1",
           f"--output_dir={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path,
                          env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    # success is "some grip came within the threshold", i.e. max reward (= -Chamfer) above -threshold
    # LeRobot 0.6.1 keeps the per-episode lists under per_task[i]["metrics"]
    (task,) = info["per_task"]
    max_rewards, successes = task["metrics"]["max_rewards"], task["metrics"]["successes"]
    assert len(max_rewards) == len(successes) == 2
    success = [r > -DEFAULT_SUCCESS_THRESHOLD for r in max_rewards]
    assert successes == success
    assert overall["pc_success"] == pytest.approx(100 * np.mean(success))
    assert -1.0 < overall["avg_max_reward"] < 0.0  # reward = -Chamfer (mean-L2) after each grip
    assert all(Path(p).is_file() for p in overall["video_paths"])
