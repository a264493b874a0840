"""Small simulator configurations shared by the tests (2k-3k particles, coarse grids)."""

from deform_dataset.config import RenderConfig, SimConfig


def small_sim(**overrides) -> SimConfig:
    return SimConfig(**{"n_particles": 3000, "grid_size": 48, **overrides})


def tiny_render() -> RenderConfig:
    return RenderConfig(image_size=256, out_size=224)

