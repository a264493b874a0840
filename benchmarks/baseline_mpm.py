"""The straightforward Taichi MLS-MPM p2g, as in Taichi's mpm examples: float atomics into
a full grid, ti.svd for every particle. Same material and grid as deform_dataset.sim; only
here so benchmarks/sim.py can time the baseline in the same run."""

import numpy as np
import taichi as ti

from deform_dataset.config import SimConfig


@ti.data_oriented
class BaselineP2G:
    def __init__(self, cfg: SimConfig, positions: np.ndarray):
        n, N = cfg.grid_size, cfg.n_particles
        self.dx, self.dt = cfg.dx, cfg.resolved_dt
        self.mu, self.lam, self.yield_stress = cfg.material.mu, cfg.material.lam, cfg.material.yield_stress
        self.x = ti.Vector.field(3, ti.f32, N)
        self.v = ti.Vector.field(3, ti.f32, N)
        self.C = ti.Matrix.field(3, 3, ti.f32, N)
        self.F = ti.Matrix.field(3, 3, ti.f32, N)
        self.grid_v = ti.Vector.field(3, ti.f32, (n, n, n))
        self.grid_m = ti.field(ti.f32, (n, n, n))
        self.x.from_numpy(positions.astype(np.float32) + np.array([0.5, 0.5, cfg.floor_height], np.float32))
        self.F.from_numpy(np.tile(np.eye(3, dtype=np.float32), (N, 1, 1)))

    @ti.kernel
    def p2g(self):
        for I in ti.grouped(self.grid_m):
            self.grid_v[I] = ti.Vector.zero(ti.f32, 3)
            self.grid_m[I] = 0.0
        inv_dx, dt, mu, lam = 1.0 / self.dx, self.dt, self.mu, self.lam
        for p in self.x:
            Xp = self.x[p] * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - base
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
            F = (ti.Matrix.identity(ti.f32, 3) + dt * self.C[p]) @ self.F[p]
            U, sig, V = ti.svd(F)
            eps = ti.Vector([ti.log(ti.max(sig[d, d], 0.05)) for d in ti.static(range(3))])
            dev = eps - eps.sum() / 3
            excess = dev.norm() - self.yield_stress / (2 * mu)
            if excess > 0:
                eps -= excess / dev.norm() * dev
            sig_new = ti.Matrix([[ti.exp(eps[0]), 0, 0], [0, ti.exp(eps[1]), 0], [0, 0, ti.exp(eps[2])]])
            F = U @ sig_new @ V.transpose()
            self.F[p] = F
            J = sig_new[0, 0] * sig_new[1, 1] * sig_new[2, 2]
            stress = 2 * mu * (F - U @ V.transpose()) @ F.transpose() + ti.Matrix.identity(ti.f32, 3) * lam * J * (J - 1)
            affine = -dt * 4 * inv_dx * inv_dx * stress + self.C[p]
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                offset = ti.Vector([i, j, k])
                weight = w[i][0] * w[j][1] * w[k][2]
                self.grid_v[base + offset] += weight * (self.v[p] + affine @ ((offset - fx) * self.dx))
                self.grid_m[base + offset] += weight

    @ti.kernel
    def grid_and_g2p(self):
        for I in ti.grouped(self.grid_m):
            if self.grid_m[I] > 0:
                self.grid_v[I] /= self.grid_m[I]
        inv_dx = 1.0 / self.dx
        for p in self.x:
            Xp = self.x[p] * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - base
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector.zero(ti.f32, 3)
            new_C = ti.Matrix.zero(ti.f32, 3, 3)
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                g_v = self.grid_v[base + ti.Vector([i, j, k])]
                weight = w[i][0] * w[j][1] * w[k][2]
                new_v += weight * g_v
                new_C += 4 * inv_dx * weight * g_v.outer_product(ti.Vector([i, j, k]) - fx)
            self.v[p], self.C[p] = new_v, new_C

    def substep(self):
        self.p2g()
        self.grid_and_g2p()
