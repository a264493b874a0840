"""The CUDA paths. Without CUDA (this CPU machine, CI) asking for it is an error, never a silent CPU
run; with a GPU the simulator and the policy agree with the CPU (skipped where there is none)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.wm_fixtures import tiny_config

REPO = Path(__file__).resolve().parent.parent
HAS_CUDA = torch.cuda.is_available()

# One episode of one grip; Taichi's arch is fixed per process, so each arch runs in its own.
SIM_SCRIPT = """
import sys
import numpy as np
from deform_dataset.config import SimConfig
from deform_dataset.episodes import simulate_episode
from deform_dataset.sim import PlasticineSim
from tests.sim_fixtures import tiny_render

sim = PlasticineSim(SimConfig(n_particles=2000, grid_size=32, arch=sys.argv[1]), render=tiny_render())
np.save(sys.argv[2], simulate_episode(sim, seed=5, grips=1, render=tiny_render()).particles[-1])
"""


def simulate(arch: str, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SIM_SCRIPT, arch, str(out)], cwd=REPO, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.skipif(HAS_CUDA, reason="checks the refusal on a machine without CUDA")
def test_cuda_simulator_without_cuda_is_an_error_not_a_cpu_run(tmp_path):
    proc = simulate("cuda", tmp_path / "cuda.npy")
    assert proc.returncode != 0 and "sim.arch=cuda was asked for but Taichi could not start CUDA" in proc.stderr
    assert not (tmp_path / "cuda.npy").exists()


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA GPU here")
def test_cuda_simulator_matches_the_cpu(tmp_path):
    from eval.metrics import chamfer_both

    for arch in ("cpu", "cuda"):
        proc = simulate(arch, tmp_path / f"{arch}.npy")
        assert proc.returncode == 0, proc.stderr[-2000:]
    cpu, gpu = np.load(tmp_path / "cpu.npy"), np.load(tmp_path / "cuda.npy")
    assert cpu.shape == gpu.shape
    # GPU float order differs (atomics); after one grip the shapes agree to well under a cell (3 cm)
    assert chamfer_both(cpu, gpu)["chamfer_l2"] < 2e-3


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA GPU here")
def test_policy_rolls_out_on_cuda_like_on_the_cpu():
    from policies.deform_wm.modeling_deform_wm import DeformWMPolicy

    torch.manual_seed(0)
    cpu = DeformWMPolicy(tiny_config(plan_bf16=False)).eval()
    torch.nn.init.normal_(cpu.dynamics.head.weight, std=0.2)  # else the delta head predicts "no change"
    gpu = DeformWMPolicy(tiny_config(plan_bf16=False, device="cuda")).to("cuda").eval()
    gpu.load_state_dict(cpu.state_dict())
    images = torch.rand(2, 3, 224, 224)
    actions = torch.rand(2, 2, 4) * 0.06
    want = cpu.rollout(images, actions)
    got = gpu.rollout(images.cuda(), actions.cuda()).cpu()
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-3)
