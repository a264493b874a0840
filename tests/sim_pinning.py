"""In a fresh process: one episode with sim.pin_threads = argv[1] ("always" / "never"), printing a
JSON line of the pinned threads, each one's CPU affinity and run time during the episode, the most any other
thread but the main one ran, and a hash
of the particles (pinning tests)."""

import hashlib
import json
import os
import sys

from deform_dataset import sim as S
from deform_dataset.config import SimConfig
from deform_dataset.episodes import simulate_episode
from tests.sim_fixtures import tiny_render

cpus = len(os.sched_getaffinity(0))
sim = S.PlasticineSim(SimConfig(n_particles=2000, grid_size=32, num_threads=cpus, pin_threads=sys.argv[1]),
                      render=tiny_render())
before = S.thread_runtimes()
episode = simulate_episode(sim, seed=5, grips=1, render=tiny_render())
ran = {t: ns - before.get(t, 0) for t, ns in S.thread_runtimes().items()}
print(json.dumps({"pinned": {t: cpu for t, cpu in S.PINNED_THREADS.items()},
                  "affinity": {t: sorted(os.sched_getaffinity(t)) for t in S.PINNED_THREADS},
                  "ran_ns": {t: ran[t] for t in S.PINNED_THREADS}, "others_ns": max(ns for t, ns in ran.items() if t not in S.PINNED_THREADS and t != os.getpid()),
                  "hash": hashlib.sha256(episode.particles.tobytes()).hexdigest()}))
