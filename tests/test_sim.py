"""Physics of the plasticine simulator, on a small configuration."""

import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deform_dataset.config import MaterialConfig, SimConfig
from deform_dataset.episodes import extent_along, sample_grip, simulate_episode
from deform_dataset.sim import ActionOutOfRange, GripAction, PlasticineSim, SimulationError
from tests.sim_fixtures import small_sim, tiny_render

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def sim():
    return PlasticineSim(small_sim(), render=tiny_render())


def strip_extent(points, action: GripAction) -> float:
    """Extent along the grip axis of the material between the fingers (a 2 cm strip, above the tips)."""
    axis = np.array([math.cos(action.r), math.sin(action.r)])
    rel = points[:, :2] - (action.x, action.y)
    across = np.abs(rel @ np.array([-axis[1], axis[0]]))
    near = (across < 0.01) & (points[:, 2] > action.z + 0.02)
    return float(np.ptp(rel[near] @ axis))


def test_grid_mass_equals_particle_mass(sim):
    sim.reset()
    sim.env_step("warm-up")
    # p2g adds to the grids without clearing them first: every substep's grid_update must leave them zeroed.
    assert not sim.grid_mm.to_numpy().any()
    sim.sort_particles()
    sim.p2g()
    # Each particle's B-spline weights sum to 1, so the blocks' grids hold exactly N particle masses,
    # each block its own share: a particle scattered twice or not at all would show here.
    N, K = sim.cfg.n_particles, sim.cfg.p2g_blocks
    assert K > 1
    mass = sim.grid_mm.to_numpy()[..., 3].reshape(K, -1).sum(axis=1)
    assert mass == pytest.approx([(b + 1) * N // K - b * N // K for b in range(K)], rel=1e-4)


def test_cube_at_rest_keeps_its_shape(sim):
    sim.reset()
    start = sim.particles()
    for _ in range(20):
        sim.env_step("rest")
    moved = np.linalg.norm(sim.particles() - start, axis=1)
    assert len(sim.particles()) == sim.cfg.n_particles
    assert moved.mean() < 1e-3 and moved.max() < 0.25 * sim.dx, (moved.mean(), moved.max())


def test_grip_squeezes_along_the_axis_spreads_across_and_stays(sim):
    sim.reset()
    action = GripAction(0.01, -0.005, 0.02, 0.4)
    before = sim.particles()
    closed = {}
    sim.grip(action, on_step=lambda s: closed.setdefault("strip", strip_extent(sim.particles(), action))
             if s == sim.grip_cfg.close_steps - 1 else None)
    after = sim.particles()
    strip_before, strip_after = strip_extent(before, action), strip_extent(after, action)
    assert strip_after < 0.6 * strip_before, (strip_before, strip_after)  # squeezed between the fingers
    _, across_before = extent_along(before, action.r)
    _, across_after = extent_along(after, action.r)
    assert across_after > across_before + 0.01  # material flows out sideways
    # Plastic: once the fingers open, at most a little of the squeeze springs back.
    squeeze = strip_before - closed["strip"]
    assert strip_after - closed["strip"] < 0.15 * squeeze, (closed["strip"], strip_after)


def test_fingers_never_end_inside_the_material(sim):
    sim.reset()
    rng = np.random.default_rng(3)
    worst = []

    def deepest_penetration(_step):
        centres, radius, length = sim.finger_cylinders()
        p = sim.particles()
        for c in centres:
            # Contact is resolved on grid nodes: within a cell of the fingertip's edge the geometry
            # is blurred, and material the tip passes over may sit at the tip's own height.
            inside_height = (p[:, 2] > c[2] - length / 2 + sim.dx) & (p[:, 2] < c[2] + length / 2)
            radial = np.linalg.norm(p[:, :2] - c[:2], axis=1)
            worst.append(float(np.max(np.where(inside_height, radius - radial, -1.0))))

    for _ in range(2):
        sim.grip(sample_grip(rng, sim.grip_cfg), on_step=deepest_penetration)
    # Contact acts on grid nodes, so particles may graze the surface by a fraction of a cell.
    assert max(worst) < 0.5 * sim.dx, max(worst)


def test_training_distribution_nearly_always_squeezes(sim):
    rng = np.random.default_rng(0)
    moved = []
    for _ in range(4):
        sim.reset()
        start = sim.particles()
        sim.grip(sample_grip(rng, sim.grip_cfg))
        moved.append(np.linalg.norm(sim.particles() - start, axis=1).mean())
    assert min(moved) > 2e-3, moved  # every grip displaced the material by millimetres on average


def test_same_seed_gives_identical_particles_in_one_process(sim):
    a = simulate_episode(sim, seed=11, grips=1, render=tiny_render())
    b = simulate_episode(sim, seed=11, grips=1, render=tiny_render())
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.frame_images, b.frame_images)
    c = simulate_episode(sim, seed=12, grips=1, render=tiny_render())
    assert not np.array_equal(a.particles, c.particles)


def test_bit_identical_across_processes_and_thread_counts():
    run = lambda threads: subprocess.run([sys.executable, "-m", "tests.sim_hash", str(threads)], cwd=REPO,
                                         capture_output=True, text=True, check=True).stdout.split()[-1]
    one, two, one_again = run(1), run(2), run(1)
    assert one == one_again
    assert one == two


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs 2 CPUs")
def test_taichi_threads_pinned_one_per_cpu_without_changing_results():
    """With as many threads as CPUs, each of Taichi's workers is pinned to its own CPU, and they are the
    threads that do the simulation's work (not some idle thread of the process); unpinned, nothing is."""
    run = lambda pin: json.loads(subprocess.run([sys.executable, "-m", "tests.sim_pinning", pin], cwd=REPO,
                                                capture_output=True, text=True, check=True).stdout.splitlines()[-1])
    pinned, free = run("always"), run("never")
    cpus = sorted(os.sched_getaffinity(0))
    assert sorted(pinned["pinned"].values()) == cpus
    assert all(pinned["affinity"][t] == [cpu] for t, cpu in pinned["pinned"].items())
    assert sum(pinned["ran_ns"].values()) > 10 * pinned["others_ns"] and min(pinned["ran_ns"].values()) > 0
    assert free["pinned"] == {}
    assert pinned["hash"] == free["hash"]


def test_pinning_refuses_threads_it_cannot_tell_apart(sim, monkeypatch, caplog):
    """Error handling: Taichi's workers are found by how long each thread ran during a spin kernel
    (faked here). A third thread that ran as long as they did means they cannot be told apart: then
    nothing is pinned and a warning says so; a clear pair is pinned one per CPU."""
    from deform_dataset import sim as sim_module

    cpus = [0, 1]  # faked too, like the pinning itself
    monkeypatch.setattr(sim_module.os, "sched_getaffinity", lambda pid: set(cpus))
    pinned = []
    monkeypatch.setattr(sim_module.os, "sched_setaffinity", lambda tid, mask: pinned.append((tid, mask)))
    caplog.set_level(logging.INFO, logger="deform_dataset.sim")
    for ran, expected in (({101: 90, 102: 80, 103: 85}, {}), ({101: 90, 102: 80, 103: 2}, {101: cpus[0], 102: cpus[1]})):
        calls = iter([{t: 0 for t in ran}, ran] * 3)
        monkeypatch.setattr(sim_module, "thread_runtimes", lambda: next(calls))
        pinned.clear()
        caplog.clear()
        assert sim_module.pin_cpu_threads(2, only_if_idle=False) == expected
        assert pinned == [(t, {c}) for t, c in expected.items()]
        assert ("could not tell" in caplog.text) == (not expected)
        assert ("pinned Taichi's CPU workers one per CPU" in caplog.text) == bool(expected)


def test_auto_pinning_steps_aside_for_another_busy_process(sim, monkeypatch, caplog):
    """sim.pin_threads="auto" pins only when no other process keeps the CPUs busy: a spinning child
    process counts as about one CPU's worth, and pin_cpu_threads then pins nothing and says why."""
    from deform_dataset import sim as sim_module

    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert sim_module.others_cpu_use(0.5) > 0.5
    finally:
        spinner.kill()
        spinner.wait()
    monkeypatch.setattr(sim_module.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.setattr(sim_module.os, "sched_setaffinity", lambda tid, mask: pytest.fail("pinned while busy"))
    monkeypatch.setattr(sim_module, "others_cpu_use", lambda seconds=0.2: 1.0)
    with caplog.at_level(logging.INFO, logger="deform_dataset.sim"):
        assert sim_module.pin_cpu_threads(2) == {}
    assert "left Taichi's 2 CPU workers unpinned: other processes kept 1.00 CPUs busy" in caplog.text


def test_p2g_blocks_change_only_the_rounding(sim):
    """The block count fixes each node's summation order, so it may move results in float32's last
    bits and no further: a block whose grid went unsummed or was summed twice would move them by cm."""
    one = PlasticineSim(small_sim(p2g_blocks=1), render=tiny_render())
    assert sim.cfg.p2g_blocks > 1
    for s in (sim, one):
        s.reset()
        s.grip(GripAction(0.01, -0.01, 0.02, 0.5))
    assert np.abs(one.particles() - one.initial_positions()).max() > 0.01  # the grip really moved material
    assert np.abs(one.particles() - sim.particles()).max() < 1e-5


def grip_to_deform(sim) -> None:
    sim.reset()
    sim.grip(GripAction(0.0, 0.0, 0.02, 0.3))


def test_warm_started_svd_matches_float64_on_deformed_material(sim):
    """The SVD skips the Jacobi rotations whose off-diagonal is below float32 resolution (most of
    the second sweep): it must still reconstruct F, keep V orthonormal and give float64's singular
    values, on material that a grip has deformed."""
    import taichi as ti

    from deform_dataset.sim import warm_started_svd

    grip_to_deform(sim)
    F_out, U_out, V_out = (ti.Matrix.field(3, 3, ti.f32, sim.x.shape) for _ in range(3))
    sig_out = ti.Vector.field(3, ti.f32, sim.x.shape)

    @ti.kernel
    def svd_of_the_next_F():
        for s, p in sim.x:
            F = (ti.Matrix.identity(ti.f32, 3) + sim.dt * sim.C[s, p]) @ sim.F[s, p]
            U, sig, V = warm_started_svd(F, sim.V[s, p])
            F_out[s, p], U_out[s, p], V_out[s, p], sig_out[s, p] = F, U, V, sig

    svd_of_the_next_F()
    F, U, V, sig = (f.to_numpy()[0].astype(np.float64) for f in (F_out, U_out, V_out, sig_out))
    assert np.abs(F - np.eye(3)).max() > 0.3  # the grip really deformed the material
    norm = np.linalg.norm(F, axis=(1, 2))
    reconstruction = np.linalg.norm(np.einsum("nij,nj,nkj->nik", U, sig, V) - F, axis=(1, 2)) / norm
    exact = np.linalg.svd(F, compute_uv=False)
    singular_values = np.abs(np.sort(sig, axis=1)[:, ::-1] - exact).max(axis=1) / exact[:, 0]
    orthonormal = np.abs(np.einsum("nji,njk->nik", V, V) - np.eye(3)).max(axis=(1, 2))
    assert reconstruction.max() < 2e-6 and singular_values.max() < 2e-6 and orthonormal.max() < 2e-6, (
        reconstruction.max(), singular_values.max(), orthonormal.max())


def test_stress_is_the_fixed_corotated_kirchhoff_stress_in_float64(sim):
    """The stress comes from the SVD's U and singular values (U diag(...) U^T): on material a grip
    has deformed and made yield, it must equal 2 mu (F - R) F^T + lam J (J - 1) I of the stored F,
    with R its polar rotation, as float64 computes it."""
    grip_to_deform(sim)
    sim.stress()  # updates F and writes affine = scale * stress + C for the next scatter
    F, C, affine = (f.to_numpy()[0].astype(np.float64) for f in (sim.F, sim.C, sim.affine))
    sim.reset()
    assert np.abs(F - np.eye(3)).max() > 0.3  # the grip really deformed the material
    W, sig, Vt = np.linalg.svd(F)
    dev = np.log(sig) - np.log(sig).mean(axis=1, keepdims=True)
    on_yield_surface = np.abs(np.linalg.norm(dev, axis=1) * 2 * sim.mu / sim.yield_stress - 1) < 1e-3
    assert on_yield_surface.sum() > 10  # some of it is yielding this very substep (~1 %)
    R, J = W @ Vt, sig.prod(axis=1)
    exact = 2 * sim.mu * (F - R) @ F.transpose(0, 2, 1) + (sim.lam * J * (J - 1))[:, None, None] * np.eye(3)
    scale = -sim.dt * 4 / sim.dx**2 * sim.inv_density
    error = np.abs((affine - C) / scale - exact).max(axis=(1, 2)) / np.abs(exact).max()
    assert error.max() < 1e-4, error.max()


def test_action_outside_the_workspace_is_refused(sim):
    with pytest.raises(ActionOutOfRange, match=r"grip x=0\.3 is outside the workspace.*y in"):
        sim.grip([0.3, 0.0, 0.02, 0.0], where="episode 0 grip 0")
    with pytest.raises(ActionOutOfRange, match="z=nan"):
        sim.grip([0.0, 0.0, float("nan"), 0.0])
    with pytest.raises(ActionOutOfRange, match=r"shape \(3,\)"):
        sim.grip([0.0, 0.0, 0.02])


def test_nan_and_escaping_particles_raise_with_the_episode_and_grip(sim):
    sim.reset()
    sim.x[0, 0] = [float("nan")] * 3
    with pytest.raises(SimulationError, match="episode 7 grip 1.*NaN"):
        sim.grip([0.0, 0.0, 0.02, 0.0], where="episode 7 grip 1")
    sim.reset()
    sim.x[0, 5] = [0.999, 0.5, 0.5]
    with pytest.raises(SimulationError, match="episode 2 grip 0.*left the domain"):
        sim.grip([0.0, 0.0, 0.02, 0.0], where="episode 2 grip 0")
    sim.reset()


@pytest.fixture(scope="module")
def one_and_three(sim):
    """The module's one-scene simulator and a three-scene one of the same setting (compiled once)."""
    return sim, PlasticineSim(sim.cfg, render=tiny_render(), scenes=3)


def test_each_scene_of_a_batch_is_bit_identical_to_simulating_it_alone(one_and_three):
    one, three = one_and_three
    actions = [GripAction(0.01, -0.005, 0.02, 0.4), GripAction(-0.02, 0.01, 0.03, -1.0), GripAction(0.0, 0.02, 0.01, 1.2)]
    one.reset()
    one.grip(actions[0])
    start = one.snapshot()  # a deformed start: every scene continues from it
    three.restore(start)
    three.grip_all(actions)
    ends = three.all_particles()
    assert ends.shape == (3, one.cfg.n_particles, 3)
    for b, action in enumerate(actions):
        one.restore(start)
        one.grip(action)
        assert np.array_equal(one.particles(), ends[b]), f"scene {b}"
        assert np.array_equal(one.render(), three.render(b)), f"scene {b}"
        assert np.array_equal(one.gripper_state(), three.gripper_state(b))
    assert not np.array_equal(ends[0], ends[1])  # the scenes really got different grips


def test_batched_scenes_refuse_ambiguous_calls_and_name_the_failing_scene(one_and_three):
    three = one_and_three[1]
    with pytest.raises(ValueError, match="3 scenes: use grip_all"):
        three.grip([0.0, 0.0, 0.02, 0.0])
    with pytest.raises(ValueError, match="grip_all got 2 actions for 3 scenes"):
        three.grip_all([[0.0, 0.0, 0.02, 0.0]] * 2)
    with pytest.raises(ActionOutOfRange, match="batch 4 scene 1: grip x=0.3"):
        three.grip_all([[0.0, 0.0, 0.02, 0.0], [0.3, 0.0, 0.02, 0.0], [0.0, 0.0, 0.02, 0.0]], where="batch 4")
    three.reset()
    three.x[2, 7] = [float("nan")] * 3
    with pytest.raises(SimulationError, match="batch 5 step 0 scene 2: NaN"):
        three.grip_all([[0.0, 0.0, 0.02, 0.0]] * 3, where="batch 5")
    with pytest.raises(ValueError, match="scenes=0"):
        PlasticineSim(small_sim(), scenes=0)


def test_bad_configurations_are_refused_with_the_limit():
    cfg = SimConfig(dt=1e-3)
    with pytest.raises(ValueError, match=r"sim.dt=0.001 is unstable.*<= 0.9\*dx/c_p = 0.000189"):
        cfg.validate()
    with pytest.raises(ValueError, match="n_particles=0"):
        SimConfig(n_particles=0).validate()
    with pytest.raises(ValueError, match="poisson_ratio=0.5"):
        SimConfig(material=MaterialConfig(poisson_ratio=0.5)).validate()
    with pytest.raises(ValueError, match=r"sim.p2g_blocks=0: expected an integer in 1..64"):
        SimConfig(p2g_blocks=0).validate()
    with pytest.raises(ValueError, match=r"sim.pin_threads='yes': expected one of \('auto', 'always', 'never'\)"):
        SimConfig(pin_threads="yes").validate()
    assert SimConfig().resolved_dt < SimConfig().dt_limit
    # Stiffer material, smaller limit: dt follows the stability rule, not a constant.
    assert SimConfig(material=MaterialConfig(youngs_modulus=2e4)).dt_limit == pytest.approx(SimConfig().dt_limit / 2)


def test_render_shows_plasticine_fingers_and_floor(sim):
    sim.reset()
    sim.set_fingers((0.0, 0.0, 0.02, 0.0, 0.3))
    img = sim.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    centre, corner = img[128, 128].astype(int), img[5, 5].astype(int)
    assert centre[0] > 150 and centre[2] < 100  # yellow cube in the middle
    assert abs(corner[0] - corner[2]) < 20  # grey floor
    finger = img[128, int(128 + 0.15 / 0.5 * 256)].astype(int)  # finger at x = +0.15 m
    assert finger.max() < 90
    sim.park_fingers()


def test_culled_splat_is_the_height_map_of_every_particle(sim):
    """splat() skips caps that lie below the surface splatted so far: the height map must be
    bit-identical to splatting every particle, on deformed material and across the image's edge."""
    import taichi as ti

    r = sim.renderer
    s, half, rad, pixel = r.cfg.image_size, r.cfg.view_size / 2, r.splat_radius, r.pixel

    @ti.kernel
    def splat_all(x: ti.template(), height: ti.template(), ox: ti.f32, oy: ti.f32, oz: ti.f32):
        r_px = ti.cast(ti.ceil(rad / pixel), ti.i32)
        for I in ti.grouped(height):
            height[I] = 0.0
        for p in range(x.shape[1]):
            wx, wy, wz = x[0, p][0] - ox, x[0, p][1] - oy, x[0, p][2] - oz
            col_c, row_c = ti.cast((wx + half) / pixel, ti.i32), ti.cast((half - wy) / pixel, ti.i32)
            for di, dj in ti.ndrange((-r_px, r_px + 1), (-r_px, r_px + 1)):
                row, col = row_c + di, col_c + dj
                if 0 <= row < s and 0 <= col < s:
                    px, py = (col + 0.5) * pixel - half - wx, half - (row + 0.5) * pixel - wy
                    if px * px + py * py < rad * rad:
                        ti.atomic_max(height[row, col], wz + ti.sqrt(rad * rad - px * px - py * py))

    def both():
        r.splat(sim.x, 0, *sim.offset)
        culled = r.height.to_numpy()
        splat_all(sim.x, r.height, *sim.offset)
        return culled, r.height.to_numpy()

    sim.reset()
    sim.grip(GripAction(0.02, -0.01, 0.03, 0.7))
    culled, full = both()
    assert (full > 0).mean() > 0.1 and np.array_equal(culled, full)
    moved = sim.particles() + (0.2, 0.1, 0.0)  # the cube across the image's right edge: half of it outside
    sim.set_particles(moved)
    culled, full = both()
    assert full[:, -1].max() > 0 and np.array_equal(culled, full)
    sim.reset()


def test_cell_centres_world_match_the_rendered_image(sim):
    """The policy's gripper-frame features place patches with cell_centres_world, from the camera
    block the export writes: a finger seen at a cell of the image must be where that says it is."""
    from deform_dataset.render import camera_geometry
    from policies.deform_wm.simulator_meta import cell_centres_world, check_camera

    check_camera(camera_geometry(sim.renderer.cfg), "the renderer")  # the frame the policy assumes

    sim.reset()
    sim.set_fingers((0.05, 0.03, 0.02, math.pi / 2, 0.3))  # fingers at (0.05, 0.18), (0.05, -0.12): no mirror fits
    img = sim.render()
    cells = 16
    centres = cell_centres_world(sim.renderer.cfg.view_size, cells)
    step = img.shape[0] // cells
    dark = img.reshape(cells, step, cells, step, 3).mean(axis=(1, 3, 4)).ravel() < 90
    near_finger = np.minimum(np.hypot(*(centres - (0.05, 0.18)).T), np.hypot(*(centres - (0.05, -0.12)).T))
    cell = sim.renderer.cfg.view_size / cells  # a mirrored axis would put them >= 0.06 m off
    assert dark.any() and (near_finger[dark] < 1.2 * cell).all(), near_finger[dark]
    sim.park_fingers()
