"""Shared fixtures for the world-model tests: a tiny synthetic grip-level dataset with the
exact schema deform_dataset exports (LeRobot v3.0, fps 1, G+1 frames per episode, last
frame a no-op action, ``splits`` in meta/info.json) and tiny policy configs.

The images are a yellow square on a dark floor whose centre follows the (x, y) of the grip
just applied and whose side follows its z, so the next frame is a learnable function of the
current frame and the action.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from deform_dataset.config import GripConfig

os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO_ID = "local/wm_tiny"
IMAGE_KEY = "observation.images.top"
FEATURES = {
    IMAGE_KEY: {"dtype": "video", "shape": (224, 224, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "z", "r", "gap"]},
    "action": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "r"]},
}
TINY_SIM = dict(n_particles=1000, grid_size=32)  # the tiny simulator of every test that runs one
# The gripper's workspace (deform_dataset.config.GripConfig), the action range the policy learns.
LOW, HIGH = (np.array([r[i] for r in GripConfig().ranges.values()], dtype=np.float32) for i in (0, 1))


def blob_image(x: float, y: float, z: float) -> np.ndarray:
    img = np.full((224, 224, 3), (30, 30, 40), dtype=np.uint8)
    cx, cy = int(112 + x / 0.06 * 70), int(112 - y / 0.06 * 70)
    half = int(12 + z / 0.12 * 24)
    img[max(cy - half, 0) : cy + half, max(cx - half, 0) : cx + half] = (230, 200, 40)
    return img


def write_synthetic_grip_dataset(root: Path, repo_id: str = REPO_ID, episodes: int = 4, val_episodes: int = 1,
                                 grips: int = 2, seed: int = 0) -> Path:
    from lerobot.datasets import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=1, features=FEATURES, root=root, use_videos=True,
                               robot_type="two_finger_gripper", streaming_encoding=True)
    for _ in range(episodes):
        grips_xyzr = rng.uniform(LOW, HIGH, size=(grips, 4)).astype(np.float32)
        pose = np.array([0.0, 0.0, 0.06, 0.0], dtype=np.float32)  # blob at rest before grip 1
        for k in range(grips + 1):
            action = grips_xyzr[min(k, grips - 1)]  # last frame: the previous grip repeated (no-op)
            state = np.append(pose, 0.02).astype(np.float32)
            ds.add_frame({IMAGE_KEY: blob_image(*pose[:3]), "observation.state": state, "action": action,
                          "task": "squeeze the plasticine cube"})
            pose = grips_xyzr[k] if k < grips else pose
        ds.save_episode()
    ds.finalize()
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["splits"] = {"train": f"0:{episodes - val_episodes}", "val": f"{episodes - val_episodes}:{episodes}"}
    info_path.write_text(json.dumps(info, indent=4))
    (root / "meta" / "deform_sim.json").write_text(json.dumps(tiny_simulator_meta()))
    return root


def tiny_simulator_meta(image_size: int = 224) -> dict:
    """meta/deform_sim.json as deform-export writes it, for a 1000-particle, 32^3 simulator."""
    from deform_dataset.config import GripConfig, RenderConfig, SimConfig
    from deform_dataset.render import camera_geometry

    render = RenderConfig(out_size=image_size)
    export = {"sim": dataclasses.asdict(SimConfig(**TINY_SIM)),
              "grip": dataclasses.asdict(GripConfig()), "render": dataclasses.asdict(render)}
    return json.loads(json.dumps({"export": export, "camera": camera_geometry(render)}))


@pytest.fixture(scope="session")
def tiny_grip_dataset(tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("wm_data") / "wm_tiny"
    write_synthetic_grip_dataset(root)
    return root, REPO_ID


TINY = dict(device="cpu", camera_view_size=0.5, encoder_input_size=56, latent_dim=32, width=32, depth=2, n_heads=2, mlp_dim=64,
            action_embed_hidden=16, cem_samples=8, cem_iterations=3, cem_elites=2, horizon=2,
            cem_prior=False)  # built without a dataset: no training grips to propose

TINY_FLAGS = ["--policy.encoder_input_size=56", "--policy.latent_dim=32", "--policy.width=32",
              "--policy.depth=1", "--policy.n_heads=2", "--policy.mlp_dim=64", "--policy.action_embed_hidden=16",
              "--policy.cem_samples=8", "--policy.cem_iterations=2", "--policy.cem_elites=2", "--policy.horizon=2"]


def tiny_config(**overrides):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from policies.deform_wm.configuration_deform_wm import DeformWMConfig

    kw = dict(TINY, input_features={IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, 224, 224))},
              output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    kw.update(overrides)
    return DeformWMConfig(**kw)


@pytest.fixture(scope="session")
def tiny_real_export(tmp_path_factory) -> tuple[Path, str]:
    """A real deform-export of 4 tiny episodes (3 train + 1 val, 2 grips, 1000 particles)."""
    try:
        from deform_dataset.config import SimConfig
        from deform_dataset.export import ExportConfig, export
    except ImportError as e:  # the simulator package is not there: fall back to the synthetic data
        pytest.skip(f"deform_dataset.export not importable: {e}")
    root = tmp_path_factory.mktemp("wm_real") / "grips"
    export(ExportConfig(root=root, repo_id="local/wm_real", episodes=4, val_episodes=1, grips=2, workers=1,
                        frames=False, sim=SimConfig(**TINY_SIM)))
    return root, "local/wm_real"
