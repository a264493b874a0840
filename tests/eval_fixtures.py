"""Tiny artefacts shared by the evaluation tests: a policy checkpoint saved the way training
saves one (with the deform_sim.json of its tiny simulator), and a goal set made by the real
simulator at a small size."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from tests.wm_fixtures import TINY_SIM

TINY_SIM_FLAGS = ["--sim.n_particles=1000", "--sim.grid_size=32"]


def make_tiny_checkpoint(folder: Path, image_size: int = 224) -> Path:
    """An untrained DeformWMPolicy (the policy helper's tiny config, CEM 4 samples x 2 iterations)
    saved with its processors: `folder/pretrained_model`."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from tests.wm_fixtures import IMAGE_KEY, tiny_config, tiny_simulator_meta

    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
    from policies.deform_wm.processor_deform_wm import make_deform_wm_pre_post_processors

    torch.manual_seed(0)
    cfg = tiny_config(cem_samples=4, cem_iterations=2, cem_elites=2, horizon=2,
                      input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))})
    policy = DeformWMPolicy(cfg)
    policy.simulator_meta = tiny_simulator_meta(image_size)  # what training copies from the dataset
    out = Path(folder) / "pretrained_model"
    policy.save_pretrained(out)
    pre, post = make_deform_wm_pre_post_processors(policy.config)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def shared_goal_set(tmp_path_factory):
    """One tiny goal set per test session (the simulator is the slow part): made on first use."""
    from eval.goals import GoalSet

    folder = tmp_path_factory.getbasetemp() / "shared_tiny_goals"
    return folder, (GoalSet.load(folder) if folder.exists() else make_tiny_goal_set(folder))


def make_tiny_goal_set(folder: Path, num: int = 2, grips: int = 2):
    from deform_dataset.config import GripConfig, RenderConfig, SimConfig
    from deform_dataset.sim import PlasticineSim

    from eval.goals import make_goal_set

    sim_cfg, grip_cfg, render_cfg = SimConfig(**TINY_SIM), GripConfig(), RenderConfig()
    sim = PlasticineSim(sim_cfg, grip_cfg, render_cfg)
    gs = make_goal_set(sim, sim_cfg, grip_cfg, render_cfg, num, grips, grips)
    gs.save(folder)
    return gs
