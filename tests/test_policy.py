"""deform_wm policy: registration, save/load, shapes, the frame-causal mask, DINOv2 loading."""

import shutil
from pathlib import Path

import pytest
import torch

from tests.wm_fixtures import REPO_ID, tiny_config, tiny_grip_dataset  # noqa: F401

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from policies.deform_wm.configuration_deform_wm import DeformWMConfig
from policies.deform_wm.encoders import DinoV2Encoder
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy, embedding_std, vicreg_terms

torch.set_num_threads(2)


def make_batch(b=2, h=3, size=224, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"observation.images.top": torch.rand(b, h + 1, 3, size, size, generator=g),
            "observation.images.top_is_pad": torch.zeros(b, h + 1, dtype=torch.bool),
            "action": torch.rand(b, h, 4, generator=g) * 0.1,
            "action_is_pad": torch.zeros(b, h, dtype=torch.bool)}


def test_registered_and_resolved_by_lerobot():
    assert PreTrainedConfig.get_choice_class("deform_wm") is DeformWMConfig
    assert get_policy_class("deform_wm") is DeformWMPolicy
    cfg = tiny_config()
    pre, post = make_pre_post_processors(cfg)  # resolved through processor_deform_wm by name
    # IDENTITY everywhere: the policy scales pixels and actions itself, so nothing may change here
    image, action = torch.rand(2, 3, 224, 224), torch.tensor([[0.01, -0.02, 0.05, 0.3], [0.0, 0.0, 0.1, -1.0]])
    out = pre({"observation.images.top": image, "action": action})
    assert torch.equal(out["observation.images.top"].cpu(), image) and torch.equal(out["action"].cpu(), action)
    assert torch.equal(post(action).cpu(), action)
    assert cfg.observation_delta_indices == [-2, -1, 0, 1] and cfg.action_delta_indices == [-2, -1, 0]


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="policy.encoder"):
        tiny_config(encoder="resnet")
    with pytest.raises(ValueError, match="encoder_input_size"):
        tiny_config(encoder_input_size=50)
    with pytest.raises(ValueError, match="cem_elites"):
        tiny_config(cem_elites=99)
    with pytest.raises(ValueError, match="cem_cost_pool"):
        tiny_config(cem_cost_pool=5)  # 56 px / 14 = 4 patches per side


def test_save_load_round_trip(tmp_path):
    stats = {"action": {"min": torch.tensor([-0.05, -0.04, 0.01, -1.0]), "max": torch.tensor([0.05, 0.04, 0.11, 1.0])}}
    policy = DeformWMPolicy(tiny_config(depth=1, horizon=3), dataset_stats=stats)
    policy.save_pretrained(tmp_path)
    loaded = DeformWMPolicy.from_pretrained(tmp_path)
    assert loaded.config.horizon == 3 and loaded.config.depth == 1 and loaded.config.type == "deform_wm"
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys()
    for k in sd:
        torch.testing.assert_close(sd[k], sd2[k], msg=k)
    torch.testing.assert_close(loaded.action_low, stats["action"]["min"])


def test_forward_backward_shapes():
    policy = DeformWMPolicy(tiny_config())
    batch = make_batch()
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert {"mse", "copy_mse", "embed_std", "embed_std_min", "vc_var", "vc_cov"} <= info.keys()
    loss.backward()
    assert policy.encoder.proj.weight.grad is not None and policy.encoder.proj.weight.grad.abs().sum() > 0
    assert all(p.grad is not None for p in policy.dynamics.parameters())
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (2,)
    z = policy.encode(batch["observation.images.top"][:, 0])
    assert z.shape == (2, 16, 32)  # 56 px / 14 = 4 x 4 patches, latent 32
    pred = policy.rollout(z, torch.zeros(2, 5, 4))
    assert pred.shape == (2, 5, 16, 32)


def test_latent_cost_pools_patch_windows():
    policy = DeformWMPolicy(tiny_config(cem_cost_pool=2))  # 4 x 4 patches -> 2 x 2 windows
    z_goal = torch.zeros(1, 16, 32)
    checker = torch.zeros(1, 4, 4, 32)
    checker[:, ::2, ::2], checker[:, 1::2, 1::2] = 1.0, 1.0  # +1 / 0 alternating: every window averages 0.5
    checker = checker.reshape(1, 16, 32)
    assert policy.latent_cost(checker, z_goal).item() == pytest.approx(0.25)
    shifted = checker.reshape(1, 4, 4, 32).roll(1, dims=2).reshape(1, 16, 32)  # texture moved: same pooled cost
    assert policy.latent_cost(shifted, z_goal).item() == pytest.approx(0.25)
    policy.config.cem_cost_pool = 1  # per patch: the paper's cost, half the entries are 1
    assert policy.latent_cost(checker, z_goal).item() == pytest.approx(0.5)
    block = torch.zeros(1, 4, 4, 32)
    block[:, :2, :2] = 1.0  # one whole window changed: pooling keeps it
    policy.config.cem_cost_pool = 2
    assert policy.latent_cost(block.reshape(1, 16, 32), z_goal).item() == pytest.approx(0.25)


def test_predict_delta_starts_as_no_change_and_reconstruction_trains_the_encoder():
    policy = DeformWMPolicy(tiny_config(predict_delta=True, recon_weight=1.0))
    batch = make_batch()
    z = policy.encode(batch["observation.images.top"][:, 0])
    torch.testing.assert_close(policy.rollout(z, torch.rand(2, 3, 4) * 0.1)[:, -1], z)  # zero-initialised head
    loss, info = policy.forward(batch)
    assert info["recon"] > 0 and loss.item() > info["mse"]
    loss.backward()
    assert policy.patch_decoder.weight.grad.abs().sum() > 0
    assert policy.encoder.proj.weight.grad.abs().sum() > 0
    assert DeformWMPolicy(tiny_config(recon_weight=0.0)).patch_decoder is None  # no decoder tensors when off


def test_grip_features_put_patches_in_the_gripper_frame():
    import math

    stats = {"action": {"min": torch.tensor([-0.1, -0.1, 0.0, -math.pi / 2]),
                        "max": torch.tensor([0.1, 0.1, 0.12, math.pi / 2])}}
    policy = DeformWMPolicy(tiny_config(), dataset_stats=stats)  # 4 x 4 patches over 0.5 m
    xy = policy.patch_xy  # (16, 2) world centres, raster order: row 0 is +y
    assert xy[0].tolist() == pytest.approx([-0.1875, 0.1875]) and xy[15].tolist() == pytest.approx([0.1875, -0.1875])
    grip = torch.tensor([[[0.0625, 0.0625, 0.06, math.pi / 2]]])  # over patch 6, fingers along +-y
    f = policy.grip_features(policy.normalize_actions(grip))[0, 0]  # (16, 3): along, across, depth
    assert f[6, :2].abs().max() < 1e-5 and f[:, 2].abs().max() < 1e-5  # depth 0.06 is mid-range: 0
    assert f[2, 0] > 0 and abs(f[2, 1]) < 1e-5  # patch 2 is +y of it: along the finger axis
    assert abs(f[5, 0]) < 1e-5 and f[5, 1] > 0  # patch 5 is -x of it: across (axis (0, 1) x -> -x)
    flipped = policy.grip_features(policy.normalize_actions(grip * torch.tensor([1, 1, 1, -1.0])))[0, 0]
    torch.testing.assert_close(flipped[:, 0], -f[:, 0])  # r and r - pi: the same grip, "along" flips


def test_frame_causal_mask_and_padding():
    torch.manual_seed(0)
    # predict_delta off: its zero-initialised head would make every output equal its input here
    dyn = DeformWMPolicy(tiny_config(predict_delta=False)).eval().predict_next
    z, a = torch.randn(2, 3, 16, 32), torch.rand(2, 3, 4) * 2 - 1
    out = dyn(z, a)
    z2, a2 = z.clone(), a.clone()
    z2[:, 2] += 5.0
    a2[:, 2] += 1.0
    out2 = dyn(z2, a2)
    torch.testing.assert_close(out[:, :2], out2[:, :2])  # earlier frames never see a later one
    assert (out[:, 2] - out2[:, 2]).abs().max() > 1e-3  # ... but the later frame does change
    valid = torch.tensor([[False, True, True], [False, False, True]])
    z3 = z.clone()
    z3[:, 0] = torch.randn(2, 16, 32)  # padded content is invisible to the valid frames
    torch.testing.assert_close(dyn(z, a, valid)[0, 1:], dyn(z3, a, valid)[0, 1:])
    # running only the valid frames at the last positions == the padded window
    torch.testing.assert_close(dyn(z, a, valid)[1, 2:], dyn(z[1:, 2:], a[1:, 2:])[0], atol=1e-5, rtol=1e-5)


def test_loss_is_masked_where_target_or_input_is_padding():
    policy = DeformWMPolicy(tiny_config()).eval()
    batch = make_batch(b=1)
    batch["observation.images.top_is_pad"][:, 3] = True  # last frame of the episode: no target
    base, _ = policy.forward(batch)
    batch2 = {k: v.clone() for k, v in batch.items()}
    batch2["observation.images.top"][:, 3] = torch.rand(1, 3, 224, 224)
    batch2["action"][:, 2] = 0.5
    changed, _ = policy.forward(batch2)
    torch.testing.assert_close(base, changed)


def test_collapse_metric_and_regulariser_see_a_constant_embedding():
    z_const = torch.ones(500, 32) * 0.3
    assert embedding_std(z_const).max() < 1e-6
    var_loss, _ = vicreg_terms(z_const, std_target=1.0)
    assert var_loss > 0.95  # a constant embedding pays the full variance hinge
    var_spread, _ = vicreg_terms(torch.randn(500, 32) * 2, std_target=1.0)
    assert var_spread < 0.05


# ---- DINOv2 ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dinov2_file(tmp_path_factory):
    torch.manual_seed(0)
    enc = DinoV2Encoder(56)
    for p in enc.parameters():
        p.data.normal_(0, 0.02)
    path = tmp_path_factory.mktemp("dino") / "dinov2_vits14_pretrain.pth"
    torch.save(enc.state_dict(), path)
    return path, enc.state_dict()


def test_dinov2_official_key_layout(dinov2_file):
    _, sd = dinov2_file
    assert len(sd) == 175 and sum(v.numel() for v in sd.values()) == 22_056_576
    assert sd["pos_embed"].shape == (1, 1370, 384) and sd["mask_token"].shape == (1, 384)
    assert sd["patch_embed.proj.weight"].shape == (384, 3, 14, 14)
    assert sd["blocks.11.attn.qkv.weight"].shape == (1152, 384) and sd["blocks.0.mlp.fc1.weight"].shape == (1536, 384)
    assert "blocks.5.ls1.gamma" in sd and "norm.weight" in sd


def test_dinov2_strict_load_cache_and_checkpoint(dinov2_file, tmp_path):
    src, sd = dinov2_file
    path = tmp_path / "weights.pth"
    path.write_bytes(src.read_bytes())
    policy = DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384, encoder_weights=str(path)))
    for k, v in policy.encoder.state_dict().items():
        torch.testing.assert_close(v, sd[k], msg=k)
    assert not any(p.requires_grad for p in policy.encoder.parameters())
    imgs = torch.rand(2, 3, 224, 224)
    z = policy.encode(imgs)
    assert z.shape == (2, 16, 384) and len(policy._feature_cache) == 2
    torch.testing.assert_close(policy.encode(imgs), z)  # cache hit, same features
    assert len(policy._feature_cache) == 2
    loss, _ = policy.forward(make_batch(b=1))
    loss.backward()  # only the dynamics learns
    assert policy.encoder.blocks[0].attn.qkv.weight.grad is None
    assert policy.dynamics.head.weight.grad is not None
    # the checkpoint carries the encoder: loading it needs no weights file
    policy.save_pretrained(tmp_path / "ckpt")
    path.unlink()
    loaded = DeformWMPolicy.from_pretrained(tmp_path / "ckpt")
    torch.testing.assert_close(loaded.encode(imgs), z)


def test_dinov2_errors(dinov2_file, tmp_path):
    with pytest.raises(ValueError, match="encoder_weights"):
        DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384))
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384, encoder_weights=str(tmp_path / "missing.pth")))
    path, sd = dinov2_file
    bad = dict(sd)
    bad["blocks.3.mlp.fc1.weight"] = torch.zeros(10, 384)
    del bad["norm.bias"]
    bad_path = tmp_path / "bad.pth"
    torch.save(bad, bad_path)
    with pytest.raises(ValueError, match=r"blocks\.3\.mlp\.fc1\.weight.*|norm\.bias"):
        DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384, encoder_weights=str(bad_path)))
    random_policy = DeformWMPolicy(tiny_config(encoder="dinov2", latent_dim=384, encoder_random_init=True))
    assert random_policy.encode(torch.rand(1, 3, 224, 224)).shape == (1, 16, 384)


def test_dinov2_matches_timm_reference_implementation():
    """Same weights, same 37x37 grid (518 px, no interpolation): identical patch features."""
    timm = pytest.importorskip("timm")
    from timm.models.vision_transformer import checkpoint_filter_fn

    torch.manual_seed(0)
    enc = DinoV2Encoder(518)
    for name, p in enc.named_parameters():
        if "gamma" in name:
            p.data.fill_(0.5)  # layer scale on: the blocks matter
        elif p.ndim >= 2:
            p.data.normal_(0, 0.05)
    ref = timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=518, init_values=1e-5).eval()
    ref.load_state_dict(checkpoint_filter_fn(dict(enc.state_dict()), ref), strict=True)
    x = torch.rand(1, 3, 518, 518)
    with torch.no_grad():
        ours, theirs = enc(x), ref.forward_features(enc.prep(x))[:, 1:]
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)
    assert theirs.std() > 0.1


# ---- the dataset -> policy contract ----------------------------------------------------------------
def _policy_from_dataset(root, **overrides):
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    cfg = tiny_config(**({"camera_view_size": None, "input_features": {}} | overrides))  # as lerobot-train starts
    return make_policy(cfg, ds_meta=LeRobotDatasetMetadata(REPO_ID, root=root))


def test_camera_geometry_and_simulator_come_from_the_dataset(tiny_grip_dataset, tmp_path):
    import json

    root, _ = tiny_grip_dataset
    meta = json.loads((root / "meta" / "deform_sim.json").read_text())
    meta["camera"]["view_size"] = 0.4  # a dataset exported with another --render.view_size
    data = tmp_path / "ds"
    shutil.copytree(root, data)
    (data / "meta" / "deform_sim.json").write_text(json.dumps(meta))
    policy = _policy_from_dataset(data)
    assert policy.config.camera_view_size == 0.4
    assert policy.patch_xy.abs().max().item() == pytest.approx(0.4 / 2 * (1 - 1 / 4))  # outermost of 4 patch centres
    policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["camera_view_size"] == 0.4
    carried = json.loads((tmp_path / "ckpt" / "deform_sim.json").read_text())
    assert carried["sim"] == meta["export"]["sim"] and carried["camera"]["view_size"] == 0.4
    loaded = DeformWMPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.camera_view_size == 0.4 and loaded.simulator_meta["grip"] == meta["export"]["grip"]
    torch.testing.assert_close(loaded.patch_xy, policy.patch_xy)


def test_missing_or_contradicting_geometry_is_an_error(tiny_grip_dataset, tmp_path):
    root, _ = tiny_grip_dataset
    data = tmp_path / "ds"
    shutil.copytree(root, data)
    with pytest.raises(ValueError, match=r"--policy.camera_view_size=0.3 contradicts .*deform_sim.json \(camera.view_size=0.5\)"):
        _policy_from_dataset(data, camera_view_size=0.3)
    (data / "meta" / "deform_sim.json").unlink()
    with pytest.raises(ValueError, match=r"ds: no meta/deform_sim.json .* pass --policy.camera_view_size=M"):
        _policy_from_dataset(data)
    assert _policy_from_dataset(data, camera_view_size=0.5).simulator_meta is None  # the flag is enough


BLOCKED_IMPORTS = """
import sys
import traceback
from importlib.abc import MetaPathFinder

class Block(MetaPathFinder):
    # lerobot.policies itself imports cv2 (its groot processor): only that import may pass.
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        by_lerobot = any("/lerobot/" in f.filename for f in traceback.extract_stack()[:-1])
        if top in ("taichi", "deform_dataset") or (top == "cv2" and not by_lerobot):
            raise ImportError(f"{name} is blocked: the policy must not need it")

sys.meta_path.insert(0, Block())
import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy
from policies.deform_wm.configuration_deform_wm import DeformWMConfig

root = sys.argv[1]
cfg = DeformWMConfig(device="cpu", encoder_input_size=56, latent_dim=32, width=32, depth=1, n_heads=2, mlp_dim=64,
                     action_embed_hidden=16, cem_samples=4, cem_iterations=2, cem_elites=2, horizon=2)
policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/wm_tiny", root=root))
ds = LeRobotDataset("local/wm_tiny", root=root, video_backend="pyav",
                    delta_timestamps={"observation.images.top": [-2.0, -1.0, 0.0, 1.0], "action": [-2.0, -1.0, 0.0]})
batch = {k: v for k, v in torch.utils.data.default_collate([ds[1], ds[2]]).items()}
loss, _ = policy.forward(batch)
loss.backward()
torch.optim.AdamW(policy.parameters(), lr=1e-3).step()
actions, info = policy.eval().plan(batch["observation.images.top"][:, 0], batch["observation.images.top"][:, -1])
assert actions.shape == (2, 2, 4), actions.shape
print("ok", policy.config.camera_view_size, [m for m in sys.modules if m.split(".")[0] in ("taichi", "deform_dataset")])
"""


def test_policy_trains_and_plans_without_the_simulator_packages(tiny_grip_dataset):
    import os
    import subprocess
    import sys

    root, _ = tiny_grip_dataset
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", BLOCKED_IMPORTS, str(root)], capture_output=True, text=True,
                          timeout=300, cwd=repo, env={**os.environ, "PYTHONPATH": str(repo), "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "ok 0.5 []"
