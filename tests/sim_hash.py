"""Run one episode in a fresh process and print a hash of its particles (determinism tests)."""

import hashlib
import sys

from deform_dataset.config import SimConfig
from deform_dataset.episodes import simulate_episode
from deform_dataset.sim import PlasticineSim
from tests.sim_fixtures import tiny_render

threads = int(sys.argv[1])
sim = PlasticineSim(SimConfig(n_particles=2000, grid_size=32, num_threads=threads), render=tiny_render())
episode = simulate_episode(sim, seed=5, grips=1, render=tiny_render())
print(hashlib.sha256(episode.particles.tobytes()).hexdigest())
