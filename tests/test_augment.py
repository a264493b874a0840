"""deform-augment: the scene's symmetries move grips, particles and images consistently, the
simulator agrees that a moved episode is one it could have recorded, and the written dataset is a
LeRobot dataset whose copies count no interaction time."""

import json
import math
import shutil

import numpy as np
import pytest

from deform_dataset.augment import (TRANSFORMS, AugmentConfig, augment, move_grips, move_points,
                                    render_boundaries)
from deform_dataset.config import GripConfig, RenderConfig, SimConfig
from deform_dataset.sim import GripAction, PlasticineSim
from tests.wm_fixtures import TINY_SIM, tiny_real_export  # noqa: F401 (fixture)


def matrix(name):
    return np.asarray(TRANSFORMS[name], dtype=np.float64)


def test_the_transforms_are_the_square_group_and_grip_axes_stay_in_range():
    mats = {name: matrix(name) for name in TRANSFORMS}
    products = {tuple((a @ b).round().astype(int).ravel()) for a in mats.values() for b in mats.values()}
    assert len(mats) == 7 and len(products) == 8  # closed: the 7 and the identity
    rng = np.random.default_rng(0)
    g = GripConfig()
    grips = np.stack([GripAction(*rng.uniform(*zip(*g.ranges.values()))).to_array() for _ in range(200)])
    for name in TRANSFORMS:
        moved = move_grips(grips, name)
        assert np.all(np.abs(moved[:, 3]) <= math.pi / 2 + 1e-6), name
        assert np.allclose(moved[:, 2], grips[:, 2])  # heights stay
        for a in moved:
            GripAction.from_array(a).validate(g, name)
        # The grip axis is the moved axis, up to its sign (the two fingers are alike).
        axis = np.stack([np.cos(grips[:, 3]), np.sin(grips[:, 3])], 1) @ matrix(name).T
        cross = axis[:, 0] * np.sin(moved[:, 3]) - axis[:, 1] * np.cos(moved[:, 3])
        assert np.allclose(cross, 0, atol=1e-5), name
    four = grips
    for _ in range(4):
        four = move_grips(four, "rot90")
    assert np.allclose(four, grips, atol=1e-5)
    assert np.allclose(move_grips(move_grips(grips, "mirror_diag"), "mirror_diag"), grips, atol=1e-5)
    p = rng.normal(size=(5, 3)).astype(np.float32)
    assert np.allclose(move_points(p, "rot90")[:, :2], np.stack([-p[:, 1], p[:, 0]], 1))


def test_a_moved_grip_simulates_to_the_moved_shape():
    """The premise: the simulator is symmetric. Grip A from the cube, and grip g(A) from the cube
    moved by g, end in particles that g maps onto each other up to float32 rounding (measured:
    < 3 um, where the grip moves particles by centimetres). Covers a turn and a mirror, with
    grip axes that wrap. (From the unmoved cube the two differ by the particle sampling, which
    at 1000 particles is as large in Chamfer terms as the grip itself.)"""
    sim = PlasticineSim(SimConfig(**TINY_SIM), GripConfig(), RenderConfig(image_size=224, out_size=224))
    start = sim.particles()
    grip = np.array([[0.02, -0.01, 0.03, 1.2]], dtype=np.float32)
    sim.grip(GripAction.from_array(grip[0]))
    after = sim.particles()
    assert np.abs(after - start).max() > 0.01
    for name in ("rot90", "mirror_diag", "mirror_x"):
        sim.reset()
        sim.set_particles(move_points(start, name))
        sim.grip(GripAction.from_array(move_grips(grip, name)[0]))
        assert np.abs(sim.particles() - move_points(after, name)).max() < 2e-5, name


def test_rendering_boundaries_again_gives_the_exported_images_and_moves_the_material_with_the_scene():
    from deform_dataset.episodes import simulate_episode

    render = RenderConfig(image_size=224, out_size=224)
    sim = PlasticineSim(SimConfig(**TINY_SIM), GripConfig(), render)
    ep = simulate_episode(sim, seed=3, grips=1, render=render)
    again = render_boundaries(sim, ep.particles, render.out_size)
    assert again.shape == ep.grip_images.shape
    assert np.abs(again.astype(int) - ep.grip_images.astype(int)).max() <= 2  # the float32 frame round trip
    # Rows run along -y, columns along +x: a turn of the scene by 90 degrees (counter-clockwise
    # seen from above) is np.rot90 of its image. Compared on the material only (the parked fingers stay).
    turned = render_boundaries(sim, move_points(ep.particles, "rot90"), render.out_size)
    floor = np.array([140, 143, 148])
    material = lambda im: np.abs(im.astype(int) - floor).sum(-1) > 30
    c = slice(40, 184)  # the middle 0.32 m of the 0.5 m view: no finger
    a, b = material(turned[-1])[c, c], np.rot90(material(ep.grip_images[-1]))[c, c]
    assert a.sum() > 1000 and (a != b).mean() < 0.01


def test_deform_augment_writes_the_moved_train_episodes_and_counts_no_interaction(tiny_real_export, tmp_path):  # noqa: F811
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from deform_dataset.export import SIM_META, episode_file
    from policies.deform_wm.action_prior import grip_windows

    src, _ = tiny_real_export
    out = tmp_path / "d4"
    summary = augment(AugmentConfig(root=src, output_root=out, transforms="rot90,mirror_x"))
    info = json.loads((out / "meta" / "info.json").read_text())
    meta, src_meta = (json.loads((r / SIM_META).read_text()) for r in (out, src))
    assert info["total_episodes"] == 4 + 2 * 3 == summary["episodes"]  # 3 train + 1 val, 2 transforms
    assert info["splits"] == {"train": "0:3,4:10", "val": "3:4"}
    assert meta["interaction"]["train_grips"] == 3 * 2  # the source's 3 train episodes of 2 grips
    assert meta["collected"]["rounds"][0]["augmented"] == ["rot90", "mirror_x"]
    ds = LeRobotDataset("local/d4", root=out)
    assert ds.meta.total_episodes == 10
    with np.load(episode_file(src / "particles", 1)) as a, np.load(episode_file(out / "particles", 4 + 3 + 1)) as b:
        assert np.allclose(b["actions"], move_grips(a["actions"], "mirror_x"))
        assert np.allclose(b["positions"], move_points(a["positions"], "mirror_x"))
    frame = ds[ds.meta.episodes["dataset_from_index"][5]]
    assert np.allclose(frame["action"].numpy(), move_grips(np.load(episode_file(src / "particles", 1))["actions"],
                                                           "rot90")[0], atol=1e-6)
    # the prior proposes the simulated episodes' windows; the copies' only when asked
    simulated = np.asarray(grip_windows(src, None, 2))
    assert simulated.shape == (3, 2, 4) and np.allclose(grip_windows(out, None, 2), simulated)
    every = np.asarray(grip_windows(out, None, 2, copies=True))
    assert every.shape == (9, 2, 4) and np.allclose(every[:3], simulated)
    assert np.allclose(every[3 + 1], move_grips(simulated[1], "rot90"), atol=1e-6)
    assert np.allclose(every[6 + 2], move_grips(simulated[2], "mirror_x"), atol=1e-6)

    with pytest.raises(ValueError, match="already holds augmented copies"):
        augment(AugmentConfig(root=out, output_root=tmp_path / "again"))
    with pytest.raises(FileExistsError, match="--overwrite=true"):
        augment(AugmentConfig(root=src, output_root=out))
    with pytest.raises(ValueError, match="--transforms='rot45'"):
        augment(AugmentConfig(root=src, output_root=tmp_path / "x", transforms="rot45"))
    lopsided = tmp_path / "lopsided"
    shutil.copytree(src, lopsided)
    m = json.loads((lopsided / SIM_META).read_text())
    m["export"]["grip"]["x_range"] = [-0.06, 0.04]
    (lopsided / SIM_META).write_text(json.dumps(m))
    with pytest.raises(ValueError, match=r"grip.x_range=\(-0.06, 0.04\)"):
        augment(AugmentConfig(root=lopsided, output_root=tmp_path / "y"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists() and not (tmp_path / "again").exists()


def test_deform_augment_user_errors_are_one_line(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    cmd = [str(Path(sys.executable).parent / "deform-augment"), f"--root={tmp_path / 'none'}",
           f"--output_root={tmp_path / 'out'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert lines[-1] == f"deform-augment: error: --root={tmp_path / 'none'}: no meta/deform_sim.json (not a deform-export dataset)"
    assert not (tmp_path / "out").exists()
