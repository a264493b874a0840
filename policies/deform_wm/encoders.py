"""Observation encoders: images (B, 3, H, W) in [0, 1] -> patch latents (B, N, D).

- LearnedPatchEncoder: 14x14 RGB patches -> Linear -> LayerNorm, trained with the dynamics
  (the paper's "LE"); collapse is prevented by the policy's patch-reconstruction loss (or,
  if their weights are set, its VICReg terms).
- DinoV2Encoder: DINOv2 ViT-S/14, frozen, parameter names identical to the official
  ``dinov2_vits14_pretrain.pth`` so that file loads with ``strict=True``. Output = patch
  tokens after the final norm (``x_norm_patchtokens``), no CLS token.
Both resize to ``encoder_input_size`` and standardise with ImageNet mean/std themselves, so
the LeRobot processors pass pixels through untouched (VISUAL: IDENTITY).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PixelPrep(nn.Module):
    """Resize to the encoder's input size and standardise with ImageNet statistics."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-2:] != (self.size, self.size):
            images = F.interpolate(images, size=(self.size, self.size), mode="bilinear",
                                   antialias=True, align_corners=False)
        return (images - self.mean) / self.std


class LearnedPatchEncoder(nn.Module):
    def __init__(self, input_size: int, patch_size: int, latent_dim: int):
        super().__init__()
        self.prep = PixelPrep(input_size)
        self.patch_size = patch_size
        self.proj = nn.Linear(3 * patch_size * patch_size, latent_dim)
        self.norm = nn.LayerNorm(latent_dim)

    def patches(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> standardised patches (B, N, 3*p*p) in raster order."""
        x = self.prep(images)
        p = self.patch_size
        b, c, h, w = x.shape
        return x.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5).reshape(b, -1, c * p * p)

    def embed(self, patches: torch.Tensor) -> torch.Tensor:
        return self.norm(self.proj(patches))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.embed(self.patches(images))


# ---- DINOv2 ViT-S/14 with the official module names ------------------------------------
class _PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x):
        return x * self.gamma


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1, self.attn, self.ls1 = nn.LayerNorm(dim, eps=1e-6), _Attention(dim, heads), _LayerScale(dim)
        self.norm2, self.mlp, self.ls2 = nn.LayerNorm(dim, eps=1e-6), _Mlp(dim, 4 * dim), _LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2Encoder(nn.Module):
    """ViT-S/14 as in facebookresearch/dinov2 (175 tensors); frozen; eval-mode always."""

    DIM, DEPTH, HEADS, PATCH, GRID = 384, 12, 6, 14, 37  # GRID: the 518 px pretraining grid

    def __init__(self, input_size: int):
        super().__init__()
        d = self.DIM
        self.prep = PixelPrep(input_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + self.GRID**2, d) * 0.02)
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference, kept for the keys
        self.patch_embed = _PatchEmbed(d, self.PATCH)
        self.blocks = nn.ModuleList(_Block(d, self.HEADS) for _ in range(self.DEPTH))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.requires_grad_(False)

    def train(self, mode: bool = True):
        return super().train(False)  # frozen: no dropout/noise, whatever the policy's mode

    def interpolated_pos_embed(self, w0: int, h0: int) -> torch.Tensor:
        """The official bicubic interpolation of the 37x37 grid (with its +0.1 offset)."""
        pos = self.pos_embed.float()
        if w0 == h0 == self.GRID:
            return pos
        m, d = self.GRID, self.DIM
        grid = pos[:, 1:].reshape(1, m, m, d).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=((w0 + 0.1) / m, (h0 + 0.1) / m), mode="bicubic",
                             antialias=False)
        if grid.shape[-2:] != (w0, h0):
            raise RuntimeError(f"DINOv2 position interpolation gave {tuple(grid.shape[-2:])}, wanted {(w0, h0)}")
        return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, d)], dim=1)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.prep(images)
        h0, w0 = x.shape[-2] // self.PATCH, x.shape[-1] // self.PATCH
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self.interpolated_pos_embed(w0, h0).to(x.dtype)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1:]


def load_dinov2_weights(encoder: DinoV2Encoder, path: str | Path | None) -> None:
    """Strictly load the official ``dinov2_vits14_pretrain.pth`` layout; name what is wrong."""
    if path is None:
        raise ValueError(
            "policy.encoder=dinov2 needs --policy.encoder_weights=PATH to the official "
            "dinov2_vits14_pretrain.pth (no download is attempted); pass "
            "--policy.encoder_random_init=true only for tests"
        )
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"DINOv2 weights file not found: {path} (policy.encoder_weights)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - UnpicklingError, RuntimeError (bad zip), EOFError, ...
        raise ValueError(f"{path} is not a PyTorch checkpoint ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                         "expected the official dinov2_vits14_pretrain.pth (policy.encoder_weights)") from None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    expected = encoder.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = [f"{k}: file {tuple(state[k].shape)} != model {tuple(v.shape)}"
             for k, v in expected.items() if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or wrong:
        raise ValueError(
            f"{path} is not a DINOv2 ViT-S/14 checkpoint in the official layout: "
            f"{len(missing)} missing keys {missing[:5]}, {len(unexpected)} unexpected keys "
            f"{unexpected[:5]}, {len(wrong)} shape mismatches {wrong[:5]}"
        )
    encoder.load_state_dict(state, strict=True)


def build_encoder(cfg) -> nn.Module:
    if cfg.encoder == "learned":
        return LearnedPatchEncoder(cfg.encoder_input_size, cfg.patch_size, cfg.latent_dim)
    return DinoV2Encoder(cfg.encoder_input_size)
