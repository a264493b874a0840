"""Top-down orthographic camera: particle splats -> height map -> shaded RGB.

An orthographic ray march from above equals a height map, so splatting each particle as a
sphere cap (atomic max) is exact for what the camera sees and ~35x cheaper than marching.
Image rows run along -y (the top of the image is +y), columns along +x.
"""

import math

import cv2
import numpy as np
import taichi as ti

from deform_dataset.config import RenderConfig

PLASTICINE_RGB = (0.96, 0.78, 0.18)
FLOOR_RGB = (0.55, 0.56, 0.58)
FINGER_RGB = (0.22, 0.24, 0.30)
LIGHT = (-0.35, 0.45, 0.82)  # unit vector, from the upper left
# splat()'s tiles, in pixels per side: which particles are among the highest, and the lowest surface
# so far (8 and 4: the fastest of the pairs tried, 4-16 and 2-4, on a gripped 10k cube)
TOP_TILE, LOW_TILE = 8, 4


def camera_geometry(cfg: RenderConfig) -> dict:
    """The images' camera as meta/deform_sim.json states it for consumers (the policy): the view
    and the frame this renderer draws in (see the module docstring)."""
    return {"view_size": cfg.view_size, "image_size": cfg.out_size, "centre_xy": [0.0, 0.0],
            "right": "+x", "down": "-y"}


def downsample(image: np.ndarray, size: int) -> np.ndarray:
    """Area-average resize (the 512 -> 224 step): no aliasing of the particle texture."""
    if image.shape[0] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


@ti.data_oriented
class TopDownRenderer:
    """Draws what it is given (particles, fingers): it holds no reference to the simulator."""

    def __init__(self, cfg: RenderConfig, cube_size: float, n_particles: int, finger_radius: float):
        self.cfg = cfg
        s = cfg.image_size
        self.pixel = cfg.view_size / s  # metres per pixel
        spacing = (cube_size**3 / n_particles) ** (1 / 3)
        self.splat_radius = 0.8 * spacing  # overlapping caps: a closed surface at any particle count
        self.spacing = spacing
        self.r_px = math.ceil(self.splat_radius / self.pixel)
        self.cube_size, self.finger_radius = cube_size, finger_radius
        self.height = ti.field(ti.f32, (s, s))
        self.smooth = ti.field(ti.f32, (s, s))
        self.rgb = ti.Vector.field(3, ti.u8, (s, s))
        self.tile_top = ti.field(ti.f32, (-(-s // TOP_TILE),) * 2)  # the highest particle centred in each tile
        self.tile_low = ti.field(ti.f32, (-(-s // LOW_TILE),) * 2)

    def render(self, x, scene: int, offset: np.ndarray, fingers_xy: np.ndarray) -> np.ndarray:
        """x: the particle field (scenes, N) (simulation frame), scene: which one to draw,
        offset: simulation frame -> world, fingers_xy: (2, 2) world x, y of the two finger axes.
        Returns (S, S, 3) uint8."""
        self.splat(x, scene, offset[0], offset[1], offset[2])
        self.blur()
        self.shade(fingers_xy[0, 0], fingers_xy[0, 1], fingers_xy[1, 0], fingers_xy[1, 1])
        return self.rgb.to_numpy()

    @ti.kernel
    def splat(self, x: ti.template(), scene: ti.i32, ox: ti.f32, oy: ti.f32, oz: ti.f32):
        """The height map of every particle's cap, splatting only those the camera can see: first
        each tile's top particles (within a particle spacing of its highest), then the others whose
        cap does not lie wholly below the surface splatted so far. A skipped cap never reaches
        above that surface, so the map is bit-identical to splatting every particle (a test
        splats them all). Of a 10k cube, gripped 1-4 times, 65-76 % of the particles are skipped."""
        s, T, TOP = self.cfg.image_size, ti.static(LOW_TILE), ti.static(TOP_TILE)
        for I in ti.grouped(self.height):
            self.height[I] = 0.0
        for I in ti.grouped(self.tile_top):
            self.tile_top[I] = -1e9
        for p in range(x.shape[1]):
            wx, wy, wz, row, col = self.centre_pixel(x, scene, p, ox, oy, oz)
            if 0 <= row < s and 0 <= col < s:
                ti.atomic_max(self.tile_top[row // TOP, col // TOP], wz)
        for p in range(x.shape[1]):
            wx, wy, wz, row, col = self.centre_pixel(x, scene, p, ox, oy, oz)
            if self.on_top(wz, row, col):
                self.cap(wx, wy, wz, row, col)
        for I in ti.grouped(self.tile_low):  # the lowest height of each tile, splatted so far
            low = 1e9
            for a, b in ti.ndrange(T, T):
                low = ti.min(low, self.height[ti.min(I[0] * T + a, s - 1), ti.min(I[1] * T + b, s - 1)])
            self.tile_low[I] = low
        for p in range(x.shape[1]):
            wx, wy, wz, row, col = self.centre_pixel(x, scene, p, ox, oy, oz)
            if not self.on_top(wz, row, col):
                r_px, low = self.r_px, 1e9
                for ti_, tj in ti.ndrange((ti.max(row - r_px, 0) // T, ti.min(row + r_px, s - 1) // T + 1),
                                          (ti.max(col - r_px, 0) // T, ti.min(col + r_px, s - 1) // T + 1)):
                    low = ti.min(low, self.tile_low[ti_, tj])
                if wz + 1.001 * self.splat_radius >= low:  # 1.001: the cap's sqrt(r * r) may round above r
                    self.cap(wx, wy, wz, row, col)

    @ti.func
    def centre_pixel(self, x: ti.template(), scene, p, ox, oy, oz):
        """A particle's position in the world frame and the pixel under it (row, column)."""
        half = self.cfg.view_size / 2
        wx, wy, wz = x[scene, p][0] - ox, x[scene, p][1] - oy, x[scene, p][2] - oz
        return wx, wy, wz, ti.cast((half - wy) / self.pixel, ti.i32), ti.cast((wx + half) / self.pixel, ti.i32)

    @ti.func
    def on_top(self, wz, row, col) -> bool:
        """Among its tile's highest (within a particle spacing), or centred outside the image."""
        s, TOP = self.cfg.image_size, ti.static(TOP_TILE)
        top = True
        if 0 <= row < s and 0 <= col < s:
            top = wz >= self.tile_top[row // TOP, col // TOP] - self.spacing
        return top

    @ti.func
    def cap(self, wx, wy, wz, row_c, col_c):
        """A sphere cap of the splat radius: each pixel it covers keeps the highest cap."""
        s, half, r = self.cfg.image_size, self.cfg.view_size / 2, self.splat_radius
        for di, dj in ti.ndrange((-self.r_px, self.r_px + 1), (-self.r_px, self.r_px + 1)):
            row, col = row_c + di, col_c + dj
            if 0 <= row < s and 0 <= col < s:
                px = (col + 0.5) * self.pixel - half - wx
                py = half - (row + 0.5) * self.pixel - wy
                d2 = px * px + py * py
                if d2 < r * r:
                    ti.atomic_max(self.height[row, col], wz + ti.sqrt(r * r - d2))

    @ti.kernel
    def blur(self):
        b = self.cfg.blur
        for i, j in self.smooth:
            total, count = 0.0, 0
            if self.height[i, j] > 0:  # blur only inside the material: sharp silhouette, smooth surface
                for di, dj in ti.ndrange((-b, b + 1), (-b, b + 1)):
                    h = self.height[ti.math.clamp(i + di, 0, self.cfg.image_size - 1),
                                    ti.math.clamp(j + dj, 0, self.cfg.image_size - 1)]
                    if h > 0:
                        total += h
                        count += 1
                total /= count
            self.smooth[i, j] = total

    @ti.kernel
    def shade(self, f0x: ti.f32, f0y: ti.f32, f1x: ti.f32, f1y: ti.f32):
        s, half, px = self.cfg.image_size, self.cfg.view_size / 2, self.pixel
        light = ti.Vector(LIGHT)
        for i, j in self.rgb:
            h = self.smooth[i, j]
            colour = ti.Vector(FLOOR_RGB)
            if h > 0:
                dhdx = (self.smooth[i, ti.min(j + 1, s - 1)] - self.smooth[i, ti.max(j - 1, 0)]) / (2 * px)
                dhdy = (self.smooth[ti.max(i - 1, 0), j] - self.smooth[ti.min(i + 1, s - 1), j]) / (2 * px)
                normal = ti.Vector([-dhdx, -dhdy, 1.0]).normalized()
                lambert = 0.35 + 0.65 * ti.max(normal.dot(light), 0.0)
                colour = ti.Vector(PLASTICINE_RGB) * lambert * (0.8 + 0.2 * ti.min(h / self.cube_size, 1.5))
            wx, wy = (j + 0.5) * px - half, half - (i + 0.5) * px
            r2 = self.finger_radius ** 2
            if (wx - f0x) ** 2 + (wy - f0y) ** 2 < r2 or (wx - f1x) ** 2 + (wy - f1y) ** 2 < r2:
                colour = ti.Vector(FINGER_RGB)
            self.rgb[i, j] = ti.cast(ti.math.clamp(colour * 255 + 0.5, 0, 255), ti.u8)
