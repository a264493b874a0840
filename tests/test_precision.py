"""bf16 autocast only where the device computes bf16 natively (policies/deform_wm/precision.py).

The expectations follow this machine's real CPU: an AMX / AVX512-BF16 CPU must get bf16 by
default, an AVX2-only one fp32, and an explicit setting is honoured on either."""

import json
import logging

import torch

from tests.wm_fixtures import tiny_config

from policies.deform_wm.modeling_deform_wm import DeformWMPolicy
from policies.deform_wm.precision import autocast, native_bf16, use_bf16

torch.set_num_threads(2)


def test_unset_follows_the_hardware_and_an_explicit_setting_is_honoured(caplog):
    native, why = native_bf16("cpu")
    assert why in ("AMX", "AVX512-BF16") if native else "without AMX or AVX512-BF16" in why
    with caplog.at_level(logging.INFO, logger="policies.deform_wm.precision"):
        assert use_bf16("cpu", None, "unset_field") is native
        assert use_bf16("cpu", True, "true_field") is True
        assert use_bf16("cpu", False, "false_field") is False
    assert f"unset_field unset: {'bf16 autocast' if native else 'fp32'} on {why}" in caplog.text
    assert ("true_field=true on" in caplog.text) is (not native)  # the emulation warning, only where it applies
    assert "false_field" not in caplog.text
    for setting, on in ((None, native), (True, True), (False, False)):
        with autocast("cpu", setting, "context_field"):
            assert torch.is_autocast_enabled("cpu") is on
    assert use_bf16("meta", True, "meta_field") is False  # autocast only on cpu and cuda


def test_the_policy_trains_and_plans_in_the_resolved_precision():
    native = native_bf16("cpu")[0]
    g = torch.Generator().manual_seed(0)
    frames, actions = torch.rand(2, 3, 3, 224, 224, generator=g), torch.rand(2, 2, 4, generator=g) * 0.05
    batch = {"observation.images.top": frames, "action": actions}
    for setting, bf16 in ((None, native), (False, False), (True, True)):
        policy = DeformWMPolicy(tiny_config(train_bf16=setting, plan_bf16=setting))
        seen = {"train": set(), "plan": set()}
        phase = "train"
        linear = next(m for m in policy.dynamics.modules() if isinstance(m, torch.nn.Linear))
        hook = linear.register_forward_hook(lambda m, i, out: seen[phase].add(out.dtype))
        policy.forward(batch)
        phase = "plan"
        out = policy.eval().rollout(frames[:, 0], actions)
        hook.remove()
        expected = {torch.bfloat16 if bf16 else torch.float32}
        assert seen == {"train": expected, "plan": expected}, setting
        assert out.dtype == torch.float32  # what callers get either way


def test_checkpoints_keep_unset_and_explicit_settings(tmp_path):
    for setting in (None, True):
        DeformWMPolicy(tiny_config(plan_bf16=setting, train_bf16=setting)).save_pretrained(tmp_path / str(setting))
        saved = json.loads((tmp_path / str(setting) / "config.json").read_text())
        assert saved["plan_bf16"] is setting and saved["train_bf16"] is setting  # not resolved on this machine
        loaded = DeformWMPolicy.from_pretrained(tmp_path / str(setting)).config
        assert loaded.plan_bf16 is setting and loaded.train_bf16 is setting
