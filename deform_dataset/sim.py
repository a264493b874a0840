"""3D MLS-MPM plasticine squeezed by two vertical cylindrical fingers (Taichi).

Material as in PlasticineLab: fixed-corotated elasticity, von Mises return mapping on the
Hencky strain. Particle-to-grid scatters fixed blocks of particles into private grids with
plain adds, summed in a fixed order (see `p2g`): bit-identical for any CPU thread count, and
faster than atomics.

Internally the domain is [0, 1]^3 with z up; the world frame (what callers see) has its
origin on the floor under the cube's centre: world = sim - (0.5, 0.5, floor_height).

`scenes=B` simulates B independent copies (episodes, or a planner's candidate grips) in one set
of kernels: every field has a leading scene axis, so one launch carries B scenes' work and there
are B times more particle blocks to share among threads. On this CPU that pays for small scenes
(launch cost dominates at 3k particles) and for two threads; one scene cannot fill a GPU at all.
Each scene's result is bit-identical to simulating it alone (the per-node sums keep their order;
see `p2g`).
"""

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import taichi as ti

from deform_dataset.config import GripConfig, RenderConfig, SimConfig

STICKY = 10.0  # floor friction >= this means no slip at all (PlasticineLab's convention)
TILE = 4  # cells per side of the columns the particles are sorted by (cache locality in p2g)
# Taichi 1.7's CPU backend hands a range-for to its threads in chunks of at least 512 iterations
# (ti.loop_config(block_dim=...) does not lower it), so a loop over a few heavy blocks would run on
# one thread: each block gets this many iterations, of which only the first works.
CPU_CHUNK = 512


class SimulationError(RuntimeError):
    """NaN, or particles leaving the domain."""


class ActionOutOfRange(ValueError):
    """A grip outside the gripper's workspace."""


@dataclass(frozen=True)
class GripAction:
    """One grip: finger midpoint (x, y), fingertip height z above the floor, rotation r about z."""

    x: float
    y: float
    z: float
    r: float

    NAMES = ("x", "y", "z", "r")

    @classmethod
    def from_array(cls, a) -> "GripAction":
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ActionOutOfRange(f"grip action has shape {a.shape}: expected (4,) = (x, y, z, r)")
        return cls(*map(float, a))

    def to_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.r], dtype=np.float32)

    def validate(self, grip: GripConfig, where: str = "") -> None:
        for name, (lo, hi) in grip.ranges.items():
            value = getattr(self, name)
            # 1e-6 of slack: a float32 round trip of a bound (r = pi/2) must stay inside.
            if not (math.isfinite(value) and lo - 1e-6 <= value <= hi + 1e-6):
                raise ActionOutOfRange(
                    f"{where + ': ' if where else ''}grip {name}={value!r} is outside the workspace "
                    f"[{lo:.4g}, {hi:.4g}]; allowed ranges: "
                    + ", ".join(f"{k} in [{a:.4g}, {b:.4g}]" for k, (a, b) in grip.ranges.items())
                )


log = logging.getLogger(__name__)
_TI_SETTINGS: tuple | None = None
PINNED_THREADS: dict[int, int] = {}  # Taichi's CPU worker threads this process pinned: {thread id: CPU}


def init_taichi(arch: str = "cpu", num_threads: int | None = None, pin_threads: str = "auto") -> None:
    """ti.init once per process. ti.gpu is never used: here it silently picks software Vulkan."""
    global _TI_SETTINGS
    settings = (arch, num_threads, pin_threads)
    if _TI_SETTINGS == settings:
        return
    if _TI_SETTINGS is not None:
        raise RuntimeError(f"Taichi already initialised with (arch, threads, pin_threads)={_TI_SETTINGS}; asked for "
                           f"{settings}. Use one setting per process.")
    kwargs = dict(arch=ti.cpu if arch == "cpu" else ti.cuda, default_fp=ti.f32, random_seed=0,
                  offline_cache=True, log_level=ti.WARN)
    if arch == "cpu" and num_threads is not None:
        kwargs["cpu_max_num_threads"] = num_threads
    ti.init(**kwargs)
    if arch == "cuda" and ti.lang.impl.current_cfg().arch != ti.cuda:
        raise RuntimeError("sim.arch=cuda was asked for but Taichi could not start CUDA (it fell back to CPU)")
    PINNED_THREADS.clear()
    if arch == "cpu" and pin_threads != "never":
        PINNED_THREADS.update(pin_cpu_threads(ti.lang.impl.current_cfg().cpu_max_num_threads,
                                              only_if_idle=pin_threads == "auto"))
    _TI_SETTINGS = settings


def thread_runtimes() -> dict[int, int]:
    """{thread id: ns it has run} for this process's threads (Linux's schedstat)."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as f:
                out[int(tid)] = int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            pass  # a thread that ended meanwhile
    return out


def others_cpu_use(seconds: float = 0.2) -> float:
    """CPUs' worth of time that other processes used over the next `seconds` (this one sleeps)."""
    def busy_and_own():
        with open("/proc/stat") as f:
            cpu = [int(v) for v in f.readline().split()[1:]]
        with open("/proc/self/stat") as f:
            own = f.read().rsplit(")", 1)[1].split()
        return sum(cpu) - cpu[3] - cpu[4], int(own[11]) + int(own[12])  # all but idle and iowait; utime + stime

    (busy0, own0), t0 = busy_and_own(), time.perf_counter()
    time.sleep(seconds)
    (busy1, own1), t1 = busy_and_own(), time.perf_counter()
    return ((busy1 - busy0) - (own1 - own0)) / os.sysconf("SC_CLK_TCK") / (t1 - t0)


def pin_cpu_threads(num_threads: int, only_if_idle: bool = True, tries: int = 3) -> dict[int, int]:
    """Pin Taichi's CPU worker threads one per CPU, as OMP_PROC_BIND does for OpenMP; -> {thread id: CPU}.

    Why: on a 2-vCPU KVM guest Linux often keeps both workers on one vCPU (every kernel launch
    wakes them, and a woken thread tends to stay near its waker), and an env step then takes
    ~85 ms on 2 threads, as on 1, instead of ~47. Only when the workers number the CPUs this
    process may use (with fewer, the scheduler has room), and with ``only_if_idle`` only when no
    other process keeps those CPUs busy: two 2-thread simulators at once ran slower pinned (median
    114 vs 106 ms per env step over 8 processes each), since a pinned worker cannot step aside. Taichi does not name its threads, so
    they are found as the ones that run a spin kernel.
    Results do not change (they are bit-identical for any thread count); {} where not pinned.
    """
    cpus, me = sorted(os.sched_getaffinity(0)), threading.get_native_id()  # me: the launching thread, not a worker
    if not (2 <= num_threads == len(cpus)) or not os.path.exists(f"/proc/self/task/{me}/schedstat"):
        return {}
    if only_if_idle and (busy := others_cpu_use()) > 0.25:
        log.info("left Taichi's %d CPU workers unpinned: other processes kept %.2f CPUs busy "
                 "(sim.pin_threads=auto; 'always' pins them anyway)", num_threads, busy)
        return {}
    out = ti.ndarray(ti.f32, max(64, 8 * num_threads) * CPU_CHUNK)  # enough chunks for every worker to take some
    spin_kernel(out, 50)  # compiles outside the measured launch
    ti.sync()
    for _ in range(tries):
        before = thread_runtimes()
        spin_kernel(out, 400)
        ti.sync()
        grown = {t: ns - before.get(t, 0) for t, ns in thread_runtimes().items() if t != me}
        ranked = sorted(grown, key=grown.get, reverse=True)
        workers = ranked[:num_threads]
        top, rest = [grown[t] for t in workers], [grown[t] for t in ranked[num_threads:]] or [0]
        # each worker took a share of the spin, and no other thread ran alongside them
        if len(workers) == num_threads and min(top) > 0.2 * max(top) and max(rest) < 0.1 * min(top):
            for tid, cpu in zip(workers, cpus):
                os.sched_setaffinity(tid, {cpu})
            log.info("pinned Taichi's CPU workers one per CPU: %s", dict(zip(workers, cpus)))
            return dict(zip(workers, cpus))
    log.warning("could not tell Taichi's %d CPU worker threads apart; left them unpinned", num_threads)
    return {}


@ti.func
def spin_value(seed, n):
    """Pure compute, no memory traffic: n dependent sin steps from a seed."""
    x = seed * 1e-4
    for _ in range(n):
        x = ti.sin(x) * 1.0001 + 0.001
    return x


@ti.kernel
def spin_kernel(out: ti.types.ndarray(dtype=ti.f32, ndim=1), n: ti.i32):
    """n sin steps per element of out: work that every CPU thread takes a share of."""
    for i in out:
        out[i] = spin_value(i, n)


@ti.func
def jacobi_rotation(S, V, p: ti.template(), q: ti.template()):
    """One exact Jacobi rotation zeroing S[p, q] (Golub & Van Loan's sym.schur2) of a symmetric S.

    Only rows and columns p and q change: written out, it is a third of the 3x3 products' work.
    """
    r = ti.static(3 - p - q)
    apq = S[p, q]
    if ti.abs(apq) > 1e-7 * (ti.abs(S[p, p]) + ti.abs(S[q, q])):  # ~ float32 resolution of the diagonal
        tau = (S[q, q] - S[p, p]) / (2 * apq)
        t = 1.0 / (tau + ti.sqrt(1 + tau * tau)) if tau >= 0 else -1.0 / (-tau + ti.sqrt(1 + tau * tau))
        c = 1.0 / ti.sqrt(1 + t * t)
        s = t * c
        srp, srq = S[r, p], S[r, q]
        S[p, p], S[q, q] = S[p, p] - t * apq, S[q, q] + t * apq
        S[p, q], S[q, p] = 0.0, 0.0
        S[r, p] = S[p, r] = c * srp - s * srq
        S[r, q] = S[q, r] = s * srp + c * srq
        for i in ti.static(range(3)):
            vp, vq = V[i, p], V[i, q]
            V[i, p], V[i, q] = c * vp - s * vq, s * vp + c * vq
    return S, V


@ti.func
def orthonormal_columns(B):
    """Gram-Schmidt on the first two columns; the third completes a right-handed frame."""
    u0 = ti.Vector([B[0, 0], B[1, 0], B[2, 0]]).normalized()
    u1 = ti.Vector([B[0, 1], B[1, 1], B[2, 1]])
    u1 = (u1 - u0.dot(u1) * u0).normalized()
    return ti.Matrix.cols([u0, u1, u0.cross(u1)])


@ti.func
def scaled_columns(M, v):
    """M diag(v), without the diagonal matrix's zero products."""
    return ti.Matrix.cols([M[:, d] * v[d] for d in ti.static(range(3))])


@ti.func
def warm_started_svd(A, V_prev):
    """SVD of a 3x3 F with det > 0, warm-started from the last substep's right singular vectors.

    F changes little per substep, so V_prev nearly diagonalises F^T F and two Jacobi sweeps
    converge to float32 precision (reconstruction error ~6e-7, like ti.svd's 5 cold sweeps)
    at half of ti.svd's cost, which was 60% of particle-to-grid. A rotation whose off-diagonal
    is already below float32 resolution is skipped: after the first sweep that is most of them,
    at the same accuracy (tests/test_sim.py checks it against float64; timings: benchmarks/sim_ab.py).
    """
    B0 = A @ V_prev  # V^T (F^T F) V as (F V)^T (F V): one product fewer
    S = B0.transpose() @ B0
    V = V_prev
    for _ in ti.static(range(2)):
        S, V = jacobi_rotation(S, V, 0, 1)
        S, V = jacobi_rotation(S, V, 1, 2)
        S, V = jacobi_rotation(S, V, 0, 2)
    V = orthonormal_columns(V)
    B = A @ V
    U = orthonormal_columns(B)
    sig = ti.Vector([U[0, d] * B[0, d] + U[1, d] * B[1, d] + U[2, d] * B[2, d] for d in ti.static(range(3))])
    return U, sig, V


@ti.data_oriented
class PlasticineSim:
    def __init__(self, sim: SimConfig | None = None, grip: GripConfig | None = None,
                 render: RenderConfig | None = None, scenes: int = 1):
        from deform_dataset.render import TopDownRenderer

        self.cfg, self.grip_cfg = sim or SimConfig(), grip or GripConfig()
        self.cfg.validate()
        if not (isinstance(scenes, int) and scenes >= 1):
            raise ValueError(f"PlasticineSim(scenes={scenes!r}): expected an integer >= 1")
        init_taichi(self.cfg.arch, self.cfg.num_threads, self.cfg.pin_threads)
        c, n, B = self.cfg, self.cfg.grid_size, scenes
        self.scenes, self.n_particles = B, c.n_particles
        self.n, self.dx, self.dt = n, c.dx, c.resolved_dt
        self.offset = np.array([0.5, 0.5, c.floor_height], dtype=np.float64)
        mat = c.material
        # Plain floats: Taichi bakes them into the kernels as constants.
        self.mu, self.lam, self.yield_stress = mat.mu, mat.lam, mat.yield_stress
        self.inv_density, self.gravity = 1.0 / mat.density, c.gravity
        self.floor_friction, self.finger_friction = c.floor_friction, c.finger_friction
        self.finger_radius, self.finger_length = self.grip_cfg.finger_radius, self.grip_cfg.finger_length
        P = (B, c.n_particles)
        self.x = ti.Vector.field(3, ti.f32, P)
        self.v = ti.Vector.field(3, ti.f32, P)
        self.C = ti.Matrix.field(3, 3, ti.f32, P)
        self.F = ti.Matrix.field(3, 3, ti.f32, P)
        self.V = ti.Matrix.field(3, 3, ti.f32, P)  # right singular vectors of F (warm start)
        self.affine = ti.Matrix.field(3, 3, ti.f32, P)  # stress + C, from stress() to p2g()
        # (momentum, mass) / p_mass per node in one 16-byte vector: one load + store per scatter;
        # one grid per particle block (see p2g), block outermost so threads never share a cache line
        self.grid_mm = ti.Vector.field(4, ti.f32, (c.p2g_blocks, B, n, n, n))
        # Each scene's particles sorted by 4x4-cell column, refreshed every env step; `order`
        # holds scene * N + particle.
        self.tiles_per_side = -(-n // TILE)
        self.order = ti.field(ti.i32, B * c.n_particles)
        self.grid_v = ti.Vector.field(3, ti.f32, (B, n, n, n))
        # Fingers: axis foot (x, y, z of the fingertip) and velocity, in sim coordinates.
        self.finger_pos = ti.Vector.field(3, ti.f32, (B, 2))
        self.finger_vel = ti.Vector.field(3, ti.f32, (B, 2))
        self.bounds = ti.field(ti.i32, (B, 7))  # per scene: min cell xyz, max cell xyz, NaN flag
        self.renderer = TopDownRenderer(render or RenderConfig(), c.cube_size, c.n_particles, self.finger_radius)
        self.reset()

    # ---- state ---------------------------------------------------------------------------
    def initial_positions(self) -> np.ndarray:
        """The cube, sampled once (scrambled Halton: even coverage, no clumps)."""
        from scipy.stats import qmc

        c = self.cfg
        u = qmc.Halton(d=3, scramble=True, seed=c.particle_seed).random(c.n_particles)
        lo = np.array([-c.cube_size / 2, -c.cube_size / 2, 0.0])
        return (lo + u * c.cube_size).astype(np.float32)

    def reset(self) -> None:
        """Every scene back to the initial cube at rest, fingers parked."""
        B, N = self.scenes, self.n_particles
        self.x.from_numpy(np.broadcast_to(self.initial_positions() + self.offset, (B, N, 3)).astype(np.float32))
        self.v.fill(0)
        self.C.fill(0)
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), (B, N, 3, 3)).copy()
        self.F.from_numpy(eye)
        self.V.from_numpy(eye)
        self.grid_mm.fill(0)  # grid_update keeps it zeroed after every substep; an interrupted one may not
        self.park_fingers()

    def snapshot(self, scene: int = 0) -> dict[str, np.ndarray]:
        """Everything a grip's outcome depends on in one scene (particle state and the parked
        fingers), so that restore(snapshot()) followed by the same grips reproduces the same
        particles bit for bit."""
        snap = {key: getattr(self, key).to_numpy()[scene] for key in ("x", "v", "C", "F", "V")}
        return snap | {"fingers": self.gripper_state(scene)}

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Put one scene's snapshot into every scene (the start of a batch of candidate grips)."""
        for key in ("x", "v", "C", "F", "V"):
            field = getattr(self, key)
            field.from_numpy(np.broadcast_to(snap[key], field.shape + snap[key].shape[1:]).copy())
        self.grid_mm.fill(0)
        self.set_fingers(np.broadcast_to(snap["fingers"], (self.scenes, 5)))

    def set_particles(self, world_xyz: np.ndarray) -> None:
        """Positions (N, 3) for every scene, or (B, N, 3) one per scene; world frame."""
        world_xyz = np.broadcast_to(world_xyz, (self.scenes, self.n_particles, 3))
        self.x.from_numpy((world_xyz + self.offset).astype(np.float32))

    def particles(self, scene: int = 0) -> np.ndarray:
        """One scene's particle positions, float32 (N, 3), world frame."""
        return self.all_particles()[scene]

    def all_particles(self) -> np.ndarray:
        """Every scene's particle positions, float32 (B, N, 3), world frame."""
        return (self.x.to_numpy().astype(np.float64) - self.offset).astype(np.float32)

    # ---- fingers ---------------------------------------------------------------------------
    def home_state(self) -> np.ndarray:
        """Where the open fingers wait between grips: at the view's edge, away from the material."""
        g = self.grip_cfg
        return np.array([0.0, 0.0, g.z_range[1], 0.0, g.home_gap], dtype=np.float32)

    def park_fingers(self) -> None:
        self.set_fingers(np.broadcast_to(self.home_state(), (self.scenes, 5)))

    def set_fingers(self, states, velocity_of_gap=0.0) -> None:
        """Place both fingers of every scene from its gripper state (x, y, z, r, gap): states (5,)
        with one scene, or (B, 5); the gap may change at a rate (a scalar, or one per scene)."""
        states = np.asarray(states, dtype=np.float64).reshape(self.scenes, 5)
        self.state = states.astype(np.float32)
        x, y, z, r, gap = states.T
        axis = np.stack([np.cos(r), np.sin(r), np.zeros_like(r)], axis=1)  # (B, 3)
        mid = np.stack([x, y, z], axis=1) + self.offset
        sign = np.array([-1.0, 1.0])[None, :, None]  # (1, 2, 1): finger 0 on the -axis side
        rate = np.broadcast_to(np.asarray(velocity_of_gap, dtype=np.float64), (self.scenes,))
        # Positions are rounded to float32 from float64 exactly as per-element writes would.
        self.finger_pos.from_numpy((mid[:, None] + sign * (gap / 2)[:, None, None] * axis[:, None]).astype(np.float32))
        self.finger_vel.from_numpy((sign * (rate / 2)[:, None, None] * axis[:, None]).astype(np.float32))

    def gripper_state(self, scene: int = 0) -> np.ndarray:
        return self.state[scene].copy()

    def finger_cylinders(self, scene: int = 0) -> tuple[np.ndarray, float, float]:
        """Centres (2, 3) of the two vertical finger cylinders (world frame), radius, length."""
        g = self.grip_cfg
        centres = self.finger_pos.to_numpy()[scene].astype(np.float64) - self.offset
        centres[:, 2] += g.finger_length / 2
        return centres.astype(np.float32), g.finger_radius, g.finger_length

    def open_gap(self, action: GripAction, particles: np.ndarray | None = None) -> float:
        """Widest material along the grip axis, plus clearance: the fingers start outside it."""
        g = self.grip_cfg
        p = (self.particles() if particles is None else particles).astype(np.float64)
        axis = np.array([math.cos(action.r), math.sin(action.r)])
        rel = p[:, :2] - (action.x, action.y)
        along, across = rel @ axis, np.abs(rel @ np.array([-axis[1], axis[0]]))
        near = (across < g.finger_radius + 2 * self.dx) & (p[:, 2] >= action.z - self.dx)
        reach = np.abs(along[near]).max() if near.any() else 0.0
        return max(2 * (reach + g.finger_radius + g.approach_clearance), g.closed_gap)

    # ---- one grip ----------------------------------------------------------------------------
    def grip(self, action, on_step: Callable[[int], None] | None = None, where: str = "") -> None:
        """Close the fingers at constant speed toward the midpoint, open them, park them at home.

        The fingers start `open_gap` apart (outside the material), close to `closed_gap` in
        `close_steps` env steps and reopen in `open_steps`. on_step(step) runs after each step.
        With several scenes, use `grip_all`.
        """
        if self.scenes != 1:
            raise ValueError(f"grip() moves one scene; this simulator has {self.scenes} scenes: use grip_all(actions)")
        self.grip_all([action], on_step, where)

    def grip_all(self, actions, on_step: Callable[[int], None] | None = None, where: str = "") -> None:
        """One grip in every scene at once: actions is a sequence of B GripActions or a (B, 4) array.
        All grips have the same number of env steps, so the scenes stay in lock step."""
        if len(actions) != self.scenes:
            raise ValueError(f"{where + ': ' if where else ''}grip_all got {len(actions)} actions for "
                             f"{self.scenes} scenes: expected one per scene")
        g = self.grip_cfg
        actions = [a if isinstance(a, GripAction) else GripAction.from_array(a) for a in actions]
        for b, a in enumerate(actions):
            a.validate(g, where if self.scenes == 1 else f"{where} scene {b}")
        particles = self.all_particles()
        gap_open = np.array([self.open_gap(a, particles[b]) for b, a in enumerate(actions)])
        gap_closed = np.minimum(g.closed_gap, gap_open)
        pose = np.array([(a.x, a.y, a.z, a.r) for a in actions])
        schedule = [(gap_open + (gap_closed - gap_open) * s / g.close_steps, (gap_closed - gap_open) / g.close_steps)
                    for s in range(g.close_steps)]
        schedule += [(gap_closed + (gap_open - gap_closed) * s / g.open_steps, (gap_open - gap_closed) / g.open_steps)
                     for s in range(g.open_steps)]
        for step, (gap, dgap) in enumerate(schedule):
            self.set_fingers(np.column_stack([pose, gap]), velocity_of_gap=dgap / self.cfg.step_dt)
            self.env_step(where=f"{where} step {step}")
            if step == len(schedule) - 1:  # opened: lift away, so grip boundaries all look alike
                self.park_fingers()
            if on_step is not None:
                on_step(step)

    def env_step(self, where: str = "") -> None:
        lo, hi = self.active_box(where)
        self.sort_particles()
        box = (*lo.tolist(), *hi.tolist())
        # Every kernel task costs 50-100 us here (Taichi's thread pool wakes a worker for each, and
        # on this VM an idle vCPU wakes through the hypervisor). So a substep is 3 launches: g2p
        # also computes the next substep's stress and moves the fingers, and grid_update sums the
        # blocks' grids and leaves them zeroed for the next p2g.
        self.stress()
        for s in range(self.cfg.substeps):
            self.p2g()
            self.grid_update(*box)
            self.g2p(s < self.cfg.substeps - 1)

    def sort_particles(self) -> None:
        """Stable sort of each scene's particles by 4x4-cell column: a p2g block then scatters
        into a compact part of its grid. Stable, so the order is deterministic and a scene's
        particles keep the order they have when simulated alone."""
        base = np.floor(self.x.to_numpy()[..., :2].reshape(-1, 2) * self.n - 0.5).astype(np.int64)
        tx, ty = base[:, 0] // TILE, base[:, 1] // TILE
        scene = np.repeat(np.arange(self.scenes), self.n_particles)
        key = (scene * self.tiles_per_side + tx) * self.tiles_per_side + ty
        self.order.from_numpy(np.argsort(key, kind="stable").astype(np.int32))

    def active_box(self, where: str) -> tuple[np.ndarray, np.ndarray]:
        """Grid cells that particles of any scene can reach this env step; also the NaN / escape check."""
        self.compute_bounds()
        margin, n = 3, self.n
        bounds = self.bounds.to_numpy()
        for scene, b in enumerate(bounds):
            at = f"{where}{f' scene {scene}' if self.scenes > 1 else ''}"
            if b[6]:
                raise SimulationError(f"{at}: NaN in particle state (the simulation diverged; lower sim.dt)")
            if b[:3].min() < 2 or b[3:6].max() > n - 3:  # the 3x3x3 stencil must stay inside the grid
                raise SimulationError(f"{at}: particles left the domain (cells {b[:3].tolist()}..{b[3:6].tolist()}, "
                                      f"grid {n}^3)")
        return np.maximum(bounds[:, :3].min(0) - margin, 0), np.minimum(bounds[:, 3:6].max(0) + margin + 1, n)

    @ti.kernel
    def compute_bounds(self):
        for s in range(self.scenes):
            for i in range(3):
                self.bounds[s, i] = 1 << 30
                self.bounds[s, 3 + i] = -(1 << 30)
            self.bounds[s, 6] = 0
        for s, p in self.x:
            xp = self.x[s, p]
            if not (xp.norm_sqr() >= 0):  # NaN fails every comparison
                self.bounds[s, 6] = 1
            else:
                cell = ti.cast(ti.math.clamp(xp * self.n, -1.0, self.n + 1.0), ti.i32)
                for i in ti.static(range(3)):
                    ti.atomic_min(self.bounds[s, i], cell[i])
                    ti.atomic_max(self.bounds[s, 3 + i], cell[i])

    # ---- MLS-MPM kernels -------------------------------------------------------------------------
    @ti.kernel
    def stress(self):
        """The first substep's stress of an env step; g2p computes the others."""
        for s, p in self.x:
            self.particle_stress(s, p)

    @ti.func
    def particle_stress(self, s, p):
        """A particle's deformation update and its affine momentum matrix (stress + APIC C):
        the expensive half of P2G, independent per particle, so it uses every thread."""
        dt, inv_dx, mu, lam = self.dt, 1.0 / self.dx, self.mu, self.lam
        stress_scale = -dt * 4 * inv_dx * inv_dx * self.inv_density  # p_vol / p_mass = 1 / density
        F = (ti.Matrix.identity(ti.f32, 3) + dt * self.C[s, p]) @ self.F[s, p]
        U, sig, V = warm_started_svd(F, self.V[s, p])
        self.V[s, p] = V
        # von Mises on the Hencky strain: project the deviatoric log-strain onto the yield surface.
        eps = ti.log(ti.max(sig, 0.05))
        dev = eps - eps.sum() / 3
        excess = dev.norm() - self.yield_stress / (2 * mu)
        if excess > 0:
            eps -= excess / dev.norm() * dev
            sig = ti.exp(eps)
            F = scaled_columns(U, sig) @ V.transpose()
        self.F[s, p] = F
        J = sig[0] * sig[1] * sig[2]
        # Fixed corotated Kirchhoff stress 2 mu (F - R) F^T + lam J (J - 1) I, with R = U V^T and
        # F = U sig V^T, is U diag(2 mu sig (sig - 1) + lam J (J - 1)) U^T: a third of the products.
        d = 2 * mu * sig * (sig - 1) + lam * J * (J - 1)
        self.affine[s, p] = stress_scale * (scaled_columns(U, d) @ U.transpose()) + self.C[s, p]

    @ti.kernel
    def p2g(self):
        """Scatter each scene's particles in p2g_blocks fixed blocks (slices of the sorted order),
        each into its own grid with plain (non-atomic) adds; a block is a CPU_CHUNK of the loop,
        so Taichi hands each block to a thread of its own.

        grid_update sums the blocks' grids in block order, so each node sums its contributions
        in a fixed order (block, then sorted position) that depends on the block count, never on
        the thread count: bit-identical for any number of threads, with no atomic read-modify-
        writes (those were half of p2g's time), and one launch per substep where 4-coloured tiles
        took four. Blocks split each scene's N particles on their own, so a scene's sums are
        those of the scene simulated alone. The grids cost p2g_blocks x 16 bytes per node.
        """
        N, K = self.n_particles, ti.static(self.cfg.p2g_blocks)
        for s, b, first in ti.ndrange(self.scenes, K, CPU_CHUNK):
            if first == 0:
                for q in range(s * N + b * N // K, s * N + (b + 1) * N // K):
                    self.scatter(s, self.order[q] - s * N, b)

    @ti.func
    def scatter(self, s, p, b):
        """One particle's momentum and mass into block b's grid, with plain (non-atomic) adds."""
        inv_dx = 1.0 / self.dx
        Xp = self.x[s, p] * inv_dx
        base = ti.cast(Xp - 0.5, ti.i32)
        fx = Xp - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
        # momentum / p_mass at node base + o: vp + affine (o - fx) dx = m0 + A o, summed up along i, j, k
        A = self.affine[s, p] * self.dx
        m0 = self.v[s, p] - A @ fx
        a = [A[:, d] for d in ti.static(range(3))]
        for i in ti.static(range(3)):
            mi = m0 + i * a[0] if ti.static(i) else m0
            for j in ti.static(range(3)):
                mij = mi + j * a[1] if ti.static(j) else mi
                for k in ti.static(range(3)):
                    m = mij + k * a[2] if ti.static(k) else mij
                    weight = w[i][0] * w[j][1] * w[k][2]
                    node = base + ti.Vector([i, j, k])
                    self.grid_mm[b, s, node] = self.grid_mm[b, s, node] + weight * ti.Vector([m[0], m[1], m[2], 1.0])

    @ti.func
    def finger_sdf(self, q, s, f):
        """Signed distance and outward normal of finger f (a vertical capped cylinder).

        Inside the finger's height range the normal is always radial, even near the tip cap:
        the fingers sweep sideways, and a cap normal there would let material slide in.
        """
        foot = self.finger_pos[s, f]
        rel_xy = ti.Vector([q[0] - foot[0], q[1] - foot[1]])
        rho = rel_xy.norm() + 1e-9
        d_rad = rho - self.finger_radius
        d_ax = ti.max(foot[2] - q[2], q[2] - (foot[2] + self.finger_length))
        radial_n = ti.Vector([rel_xy[0] / rho, rel_xy[1] / rho, 0.0])
        axial_n = ti.Vector([0.0, 0.0, 1.0 if q[2] > foot[2] + self.finger_length / 2 else -1.0])
        sdf, n = d_rad, radial_n
        if d_ax > 0 and d_rad > 0:  # beyond an edge of a cap
            sdf = ti.sqrt(d_rad * d_rad + d_ax * d_ax)
            n = (d_rad * radial_n + d_ax * axial_n) / sdf
        elif d_ax > 0:  # straight above or below a cap
            sdf, n = d_ax, axial_n
        return sdf, n

    @ti.func
    def coulomb(self, v_rel, n, friction):
        """Remove the approaching normal velocity; the tangential part loses friction * |v_n|."""
        vn = v_rel.dot(n)
        out = v_rel
        if vn < 0:
            vt = v_rel - vn * n
            vt_norm = vt.norm() + 1e-12
            out = ti.max(0.0, vt_norm + friction * vn) / vt_norm * vt
        return out

    @ti.kernel
    def grid_update(self, x0: ti.i32, y0: ti.i32, z0: ti.i32, x1: ti.i32, y1: ti.i32, z1: ti.i32):
        floor_cell = self.cfg.boundary_cells
        for s, i, j, k in ti.ndrange(self.scenes, (x0, x1), (y0, y1), (z0, z1)):
            I = ti.Vector([i, j, k])
            v = ti.Vector.zero(ti.f32, 3)
            mm = ti.Vector.zero(ti.f32, 4)
            for b in ti.static(range(self.cfg.p2g_blocks)):  # in block order: see p2g
                mm += self.grid_mm[b, s, I]
                self.grid_mm[b, s, I] = ti.Vector.zero(ti.f32, 4)  # zeroed for the next substep's p2g
            if mm[3] > 0:
                v = ti.Vector([mm[0], mm[1], mm[2]]) / mm[3]
                v[2] -= self.dt * self.gravity
                q = I * self.dx
                for f in ti.static(range(2)):
                    sdf, n = self.finger_sdf(q, s, f)
                    if sdf < 0.5 * self.dx:  # a half-cell contact band keeps particles off the surface
                        v = self.finger_vel[s, f] + self.coulomb(v - self.finger_vel[s, f], n, self.finger_friction)
                if I[2] <= floor_cell:  # the node on the floor plane too: else the floor grips particles with only 1/8 of their weight
                    if ti.static(self.floor_friction >= STICKY):
                        v = ti.Vector.zero(ti.f32, 3)
                    else:
                        v = self.coulomb(v, ti.Vector([0.0, 0.0, 1.0]), self.floor_friction)
                for d in ti.static(range(2)):  # side walls: free-slip
                    if (I[d] < floor_cell and v[d] < 0) or (I[d] > self.n - floor_cell and v[d] > 0):
                        v[d] = 0
            self.grid_v[s, I] = v

    @ti.kernel
    def g2p(self, next_stress: ti.template()):
        inv_dx = 1.0 / self.dx
        for s, p in self.x:
            Xp = self.x[s, p] * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - base
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
            # C = 4 inv_dx sum w g_v (o - fx)^T = 4 inv_dx (sum w g_v o^T - new_v fx^T): column d sums o[d] w g_v
            new_v = ti.Vector.zero(ti.f32, 3)
            wgo = [ti.Vector.zero(ti.f32, 3) for _ in ti.static(range(3))]
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                o = ti.static((i, j, k))
                wg = w[i][0] * w[j][1] * w[k][2] * self.grid_v[s, base + ti.Vector([i, j, k])]
                new_v += wg
                for d in ti.static(range(3)):
                    if ti.static(o[d] == 1):
                        wgo[d] += wg
                    elif ti.static(o[d] == 2):
                        wgo[d] += 2 * wg
            new_C = 4 * inv_dx * (ti.Matrix.cols(wgo) - new_v.outer_product(fx))
            self.v[s, p], self.C[s, p] = new_v, new_C
            self.x[s, p] += self.dt * new_v
            if ti.static(next_stress):
                self.particle_stress(s, p)
            if p == 0:  # one iteration per scene moves its fingers: a serial loop would be one more launch
                for f in ti.static(range(2)):
                    self.finger_pos[s, f] += self.dt * self.finger_vel[s, f]

    # ---- images ------------------------------------------------------------------------------
    def render(self, scene: int = 0) -> np.ndarray:
        """Top-down orthographic RGB image of one scene, uint8 (S, S, 3), S = render.image_size (512)."""
        feet = self.finger_pos.to_numpy()[scene].astype(np.float64) - self.offset
        return self.renderer.render(self.x, scene, self.offset, feet[:, :2])
