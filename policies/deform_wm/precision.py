"""bf16 autocast where the hardware computes bf16, fp32 where it would only emulate it.

bf16 pays only with native bf16 units: on a CPU with AMX (Sapphire Rapids and later) the ViT runs
2-3x faster in bf16 than in fp32 (the policy README's speed table), but on an AVX2-only CPU (an
AMD EPYC without AVX512-BF16, 2026-12-17) bf16 matmuls run at 1.3 GFLOP/s against fp32's 104, and
a training step of the demo model takes 14 s instead of 1.1 s. So the config's ``train_bf16`` /
``plan_bf16`` default to None: bf16 where this device has it natively (CUDA with bf16; a CPU with
AMX or AVX512-BF16), fp32 elsewhere, logged once. An explicit True is honoured everywhere, with a
warning where it is emulated.
"""

from __future__ import annotations

import functools
import logging
from contextlib import nullcontext

import torch

log = logging.getLogger(__name__)
_REPORTED: set[tuple[str, str, bool | None]] = set()
CPU_BF16_UNITS = (("_is_amx_tile_supported", "AMX"), ("_is_avx512_bf16_supported", "AVX512-BF16"))


def native_bf16(device: torch.device | str) -> tuple[bool, str]:
    """(whether this device computes bf16 natively, the unit or the CPU capability that decided it)."""
    return _native_bf16(torch.device(device).type)


@functools.cache  # the hardware does not change; autocast() asks once per planning micro-batch
def _native_bf16(device_type: str) -> tuple[bool, str]:
    if device_type == "cuda":
        ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        return ok, "CUDA bf16" if ok else "CUDA without bf16"
    if device_type == "cpu":
        for probe, unit in CPU_BF16_UNITS:
            if getattr(torch.cpu, probe, lambda: False)():
                return True, unit
        return False, f"this CPU ({torch.backends.cpu.get_cpu_capability()}, without AMX or AVX512-BF16)"
    return False, f"{device_type} (no bf16 autocast here)"


def use_bf16(device: torch.device | str, setting: bool | None, field: str) -> bool:
    """Resolve a config's bf16 field: None -> native_bf16(device); True / False as given."""
    device = torch.device(device)
    if device.type not in ("cpu", "cuda"):
        return False
    native, why = native_bf16(device)
    chosen = native if setting is None else bool(setting)
    key = (device.type, field, setting)
    if key not in _REPORTED:
        _REPORTED.add(key)
        if setting and not native:
            log.warning(f"{field}=true on {why}: bf16 is emulated there (12-17x slower than fp32 on an AVX2 "
                        f"CPU, policies/deform_wm/precision.py); leave {field} unset (null) to compute in fp32")
        elif setting is None:
            log.info(f"{field} unset: {'bf16 autocast' if chosen else 'fp32'} on {why}")
    return chosen


def autocast(device: torch.device | str, setting: bool | None, field: str):
    """torch.autocast to bf16 where use_bf16 says so, else a no-op context."""
    device = torch.device(device)
    return torch.autocast(device.type, dtype=torch.bfloat16) if use_bf16(device, setting, field) else nullcontext()
