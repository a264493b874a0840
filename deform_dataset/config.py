"""Every constant of the simulator, the gripper, the renderer and the export in one place.

World frame: right-handed, z up, origin on the floor under the cube's centre. Units are the
simulator's: lengths in metres (the cube is 0.2 m wide), time in seconds, angles in radians.
The MPM domain is the cube [-0.5, 0.5] x [-0.5, 0.5] x [-floor_height, 1 - floor_height].
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field


PIN_THREADS = ("auto", "always", "never")  # SimConfig.pin_threads

@dataclass
class MaterialConfig:
    """PlasticineLab's plasticine: fixed-corotated elasticity + von Mises on the Hencky strain."""

    youngs_modulus: float = 5e3  # Pa
    poisson_ratio: float = 0.2
    yield_stress: float = 50.0  # Pa
    density: float = 1.0  # kg / m^3 (PlasticineLab's value; only ratios matter)

    def validate(self) -> None:
        if not self.youngs_modulus > 0:
            raise ValueError(f"sim.material.youngs_modulus={self.youngs_modulus}: expected > 0")
        if not 0.0 <= self.poisson_ratio < 0.5:
            raise ValueError(f"sim.material.poisson_ratio={self.poisson_ratio}: expected in [0, 0.5)")
        if not self.yield_stress > 0:
            raise ValueError(f"sim.material.yield_stress={self.yield_stress}: expected > 0")
        if not self.density > 0:
            raise ValueError(f"sim.material.density={self.density}: expected > 0")

    @property
    def mu(self) -> float:
        return self.youngs_modulus / (2 * (1 + self.poisson_ratio))

    @property
    def lam(self) -> float:
        e, nu = self.youngs_modulus, self.poisson_ratio
        return e * nu / ((1 + nu) * (1 - 2 * nu))

    @property
    def p_wave_speed(self) -> float:
        return math.sqrt((self.lam + 2 * self.mu) / self.density)


@dataclass
class SimConfig:
    n_particles: int = 10_000
    grid_size: int = 64  # cells per side of the unit domain
    boundary_cells: int = 3  # the floor lies this many cells above the domain's bottom; walls as far in
    dt: float | None = None  # None: derived from the stability rule (dt_safety * dt_limit)
    dt_safety: float = 0.8
    substeps: int = 20  # MPM substeps per env step
    material: MaterialConfig = field(default_factory=MaterialConfig)
    cube_size: float = 0.2  # m, side of the initial cube
    gravity: float = 9.81  # m/s^2
    # Coulomb coefficient of the floor; >= 10 is sticky (PlasticineLab's convention). Sticky by
    # default: grips last 0.1 s of simulated time, so a slippery floor lets the momentum they
    # give carry the cube ~7 cm per grip, where real plasticine squeezed slowly stays put.
    floor_friction: float = 10.0
    finger_friction: float = 0.3  # Coulomb coefficient of the fingers
    particle_seed: int = 0  # the initial cube's particle sampling: the same in every episode
    arch: str = "cpu"  # "cpu" or "cuda"; never ti.gpu (it picks slow software Vulkan here)
    num_threads: int | None = None  # CPU threads for Taichi; None = Taichi's default
    # Pin Taichi's CPU threads one per CPU when they number the CPUs this process may use (see
    # sim.pin_cpu_threads: a 2-vCPU VM otherwise often runs both on one): "auto" only when those
    # CPUs are otherwise idle at ti.init (pinned threads cannot step aside for another busy
    # process), "always", or "never". Never changes results.
    pin_threads: str = "auto"
    # Particle-to-grid scatters each scene's particles in this many fixed blocks, one thread each,
    # into private grids summed in block order: results depend on it in their last bits, never on
    # num_threads. More blocks than threads lets a late-waking thread still take a share.
    p2g_blocks: int = 4

    @property
    def dx(self) -> float:
        return 1.0 / self.grid_size

    def processes_for(self, cpus: int | None = None) -> int:
        """Simulation processes that keep `cpus` (default: the CPUs this process may use) busy at
        num_threads (1 unless set) each: one-thread processes keep a core busy each, where one
        Taichi process does not (2 cores, 4 episodes: simulate 38-41 s on 2 one-thread processes vs
        50-54 s on one 2-thread process, session 57). One with arch=cuda: they would share one GPU."""
        if self.arch != "cpu":
            return 1
        cpus = len(os.sched_getaffinity(0)) if cpus is None else cpus
        return max(1, cpus // (self.num_threads or 1))

    @property
    def floor_height(self) -> float:
        """Height of the floor above the bottom of the MPM domain (boundary_cells cells)."""
        return self.boundary_cells * self.dx

    @property
    def dt_limit(self) -> float:
        """Explicit MPM stability: dt <= 0.9 dx / c_p (measured here: E 5e3 stable at 2e-4, not 3e-4)."""
        return 0.9 * self.dx / self.material.p_wave_speed

    @property
    def step_dt(self) -> float:
        return self.resolved_dt * self.substeps

    @property
    def resolved_dt(self) -> float:
        return self.dt if self.dt is not None else self.dt_safety * self.dt_limit

    def validate(self) -> None:
        self.material.validate()
        if self.n_particles <= 0:
            raise ValueError(f"sim.n_particles={self.n_particles}: expected a positive particle count")
        if not 1 <= self.boundary_cells < self.grid_size // 4:
            raise ValueError(f"sim.boundary_cells={self.boundary_cells}: expected 1..{self.grid_size // 4 - 1}")
        if self.grid_size < 16:
            raise ValueError(f"sim.grid_size={self.grid_size}: expected >= 16 cells per side")
        if not (isinstance(self.p2g_blocks, int) and 1 <= self.p2g_blocks <= 64):
            raise ValueError(f"sim.p2g_blocks={self.p2g_blocks!r}: expected an integer in 1..64")
        if self.substeps <= 0:
            raise ValueError(f"sim.substeps={self.substeps}: expected >= 1")
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f"sim.dt={self.dt}: expected > 0")
        if self.dt is not None and self.dt > self.dt_limit:
            raise ValueError(
                f"sim.dt={self.dt:.3g} is unstable: explicit MPM needs dt <= 0.9*dx/c_p = {self.dt_limit:.3g} s "
                f"(dx={self.dx:.4g} m, c_p={self.material.p_wave_speed:.3g} m/s for E={self.material.youngs_modulus:g}, "
                f"nu={self.material.poisson_ratio:g}, density={self.material.density:g})"
            )
        if not 0 < self.cube_size <= 0.5:
            raise ValueError(f"sim.cube_size={self.cube_size}: expected in (0, 0.5] m")
        if self.arch not in ("cpu", "cuda"):
            raise ValueError(f"sim.arch={self.arch!r}: expected 'cpu' or 'cuda'")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"sim.num_threads={self.num_threads}: expected >= 1")
        if self.pin_threads not in PIN_THREADS:
            raise ValueError(f"sim.pin_threads={self.pin_threads!r}: expected one of {PIN_THREADS}")


@dataclass
class GripConfig:
    """A grip: the fingers close at constant speed for `close_steps`, then open for `open_steps`."""

    close_steps: int = 30
    open_steps: int = 10
    finger_radius: float = 0.025  # m
    finger_length: float = 0.2  # m, the fingers reach from z to z + finger_length
    closed_gap: float = 0.11  # m, distance between the finger axes when fully closed (surfaces 6 cm apart)
    home_gap: float = 0.44  # m, between the finger axes while parked between grips (at the view's edge)
    approach_clearance: float = 0.02  # m, between material and finger surface when a grip starts
    # Workspace: actions outside these ranges are refused. z is the fingertip height above the floor.
    x_range: tuple[float, float] = (-0.06, 0.06)
    y_range: tuple[float, float] = (-0.06, 0.06)
    z_range: tuple[float, float] = (0.0, 0.12)
    r_range: tuple[float, float] = (-math.pi / 2, math.pi / 2)
    # Training distribution (inside the workspace): nearly every grip squeezes the cube.
    sample_xy_std: float = 0.02  # m, Gaussian around the centre, clipped to the workspace
    sample_z_range: tuple[float, float] = (0.0, 0.08)  # uniform fingertip height

    @property
    def steps(self) -> int:
        return self.close_steps + self.open_steps

    def validate(self, sim: SimConfig) -> None:
        """Before any work: a workspace inside the domain whose grips, and whose sampled grips, can
        reach the cube (a workspace beside it would export grips that never touch the material)."""
        flag = lambda name: f"--grip.{name}=[{getattr(self, name)[0]}, {getattr(self, name)[1]}]"
        for name in ("x_range", "y_range", "z_range", "r_range", "sample_z_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{flag(name)}: expected finite bounds")
            if lo > hi:
                raise ValueError(f"{flag(name)} is inverted: expected [low, high] with low <= high")
        wall, half = 0.5 - 3 * sim.dx, sim.cube_size / 2  # the side walls' boundary cells; the cube's half-width
        for name in ("x_range", "y_range"):
            lo, hi = getattr(self, name)
            if lo < -wall or hi > wall:
                raise ValueError(f"{flag(name)} leaves the simulation domain: expected within [{-wall:.4g}, {wall:.4g}] m")
            if hi < -half or lo > half:
                raise ValueError(f"{flag(name)} never reaches the material: the cube spans [{-half:.4g}, {half:.4g}] m "
                                 "around the origin; the grip midpoint must be able to lie over it")
        top = 1 - sim.floor_height - 3 * sim.dx - self.finger_length
        if self.z_range[0] < 0 or self.z_range[1] > top:
            raise ValueError(f"{flag('z_range')} leaves the simulation domain: expected fingertip heights within "
                             f"[0, {top:.4g}] m (the floor, and the domain's top minus the {self.finger_length} m fingers)")
        lo, hi = self.sample_z_range
        if lo < self.z_range[0] or hi > self.z_range[1]:
            raise ValueError(f"{flag('sample_z_range')} is not inside {flag('z_range')}: grips would be refused")
        if lo >= sim.cube_size:
            raise ValueError(f"{flag('sample_z_range')} never reaches the material: the fingertips must go below "
                             f"the cube's top at {sim.cube_size} m")
        if not (math.isfinite(self.sample_xy_std) and self.sample_xy_std >= 0):
            raise ValueError(f"--grip.sample_xy_std={self.sample_xy_std}: expected a finite value >= 0 m")
        if self.finger_radius <= 0 or self.closed_gap <= 2 * self.finger_radius:
            raise ValueError(f"--grip.closed_gap={self.closed_gap}, --grip.finger_radius={self.finger_radius}: "
                             "expected a radius > 0 and closed fingers apart (closed_gap > 2 x radius)")
        if self.close_steps < 1 or self.open_steps < 1:
            raise ValueError(f"--grip.close_steps={self.close_steps}, --grip.open_steps={self.open_steps}: expected >= 1")

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        return {"x": self.x_range, "y": self.y_range, "z": self.z_range, "r": self.r_range}


@dataclass
class RenderConfig:
    image_size: int = 512  # rendered top-down image, pixels per side
    out_size: int = 224  # area-downsampled size stored in the datasets
    view_size: float = 0.5  # m of floor across the image, centred on the origin
    blur: int = 4  # half-width of the height-map box blur (smooths particle splats)

    def validate(self) -> None:
        if not 1 <= self.out_size <= self.image_size:
            raise ValueError(f"render.out_size={self.out_size}: expected 1..render.image_size={self.image_size}")
        if not self.view_size > 0:
            raise ValueError(f"render.view_size={self.view_size}: expected > 0 m")
        if self.blur < 0:
            raise ValueError(f"render.blur={self.blur}: expected >= 0")


@dataclass
class EpisodeConfig:
    """Recording rates (the number of grips per episode is the export's --grips)."""

    fps: int = 13  # control-rate dataset: a 40-step grip lasts 40 / 13 = 3.1 s of recorded time
    grip_fps: int = 1  # grip-level dataset: one frame per grip boundary


def config_from_dict(cls, data: dict, where: str):
    """Rebuild a (nested) config dataclass from its asdict() form; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} field(s) {unknown}; known: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        hint = hints.get(key)
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = config_from_dict(hint, value, f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)  # JSON turned the tuple ranges into lists
        kwargs[key] = value
    return cls(**kwargs)


EXPORT_PARTS = {"sim": SimConfig, "grip": GripConfig, "render": RenderConfig}


def export_settings_with_defaults(export: dict, where: str) -> dict:
    """An export's recorded settings with the simulator configs completed by today's defaults, so
    a dataset recorded before a field existed (it then had the default's value) compares equal."""
    out = dict(export)
    for part, cls in EXPORT_PARTS.items():
        if part in out:
            out[part] = dataclasses.asdict(config_from_dict(cls, out[part], f"{where}: {part}"))
    return out
