"""ViT latent dynamics: patch latents of H frames + their actions -> next-frame patch latents.

No CLS token, no pooling. Tokens = projected patch latents + learned spatial and temporal
position embeddings + the action embedding of their frame (an MLP of the 4-d grip, added
to every patch of that frame; optionally plus an MLP of each patch's position in the gripper's
frame). Attention is frame-causal through PyTorch SDPA: a patch sees
every patch of its own and earlier frames, and never a frame flagged as padding (its own
frame stays visible so a padded row is never empty). Because padded frames are invisible and
take no temporal position, running on the valid frames alone gives the same outputs: the
rollouts use this to skip padded tokens.
Output at frame position i is the prediction of frame i+1 (teacher forcing in training); with
``predict_delta`` the head gives the change z_{i+1} - z_i, added to the input latent.

With ``uncertainty_head`` a second head gives the log-variance of each output latent's error, from
the detached features (the mean's training does not see it); ``forward(..., with_logvar=True)``
and ``step`` return it beside the mean.

Temporal positions are anchored at the first real frame (``first_anchored``: a frame's position
is how many real frames precede it) or, in checkpoints from before that, at the newest frame.
First-anchored, a frame's tokens never change once computed (they see only earlier frames, at
fixed positions), so a rollout can keep every layer's keys and values and compute only the new
frame's tokens per step (``step``); last-anchored, every step shifts every position.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Block(nn.Module):
    def __init__(self, width: int, heads: int, mlp_dim: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.proj = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_dim), nn.GELU(), nn.Linear(mlp_dim, width),
                                 nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, past: tuple | None = None):
        """x (B, n, d) -> (B, n, d) and this layer's keys and values (B, heads, L, d/heads), where
        L counts ``past`` (the keys and values of earlier tokens, which x's queries also attend)."""
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if past is not None:
            k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        x = x + self.proj(a.transpose(1, 2).reshape(b, n, d))
        return x + self.mlp(self.norm2(x)), (k, v)


class LatentDynamics(nn.Module):
    def __init__(self, latent_dim: int, n_patches: int, n_history: int, action_dim: int, width: int,
                 depth: int, heads: int, mlp_dim: int, action_hidden: int, dropout: float = 0.0,
                 predict_delta: bool = False, grip_features: int = 0, first_anchored: bool = True,
                 uncertainty_head: bool = False):
        super().__init__()
        self.n_patches, self.n_history, self.predict_delta = n_patches, n_history, predict_delta
        self.first_anchored = first_anchored
        self.latent_in = nn.Linear(latent_dim, width)
        self.spatial_pos = nn.Parameter(torch.randn(1, 1, n_patches, width) * 0.02)
        self.temporal_pos = nn.Parameter(torch.randn(1, n_history, 1, width) * 0.02)
        self.action_encoder = nn.Sequential(nn.Linear(action_dim, action_hidden), nn.GELU(),
                                            nn.Linear(action_hidden, width))
        self.grip_encoder = None  # per-patch features of the action (gripper frame), if given
        if grip_features:
            self.grip_encoder = nn.Sequential(nn.Linear(grip_features, action_hidden), nn.GELU(),
                                              nn.Linear(action_hidden, width))
        self.blocks = nn.ModuleList(Block(width, heads, mlp_dim, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, latent_dim)
        if predict_delta:  # start from "the grip changes nothing", the right prior for most patches
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        self.logvar_head = None
        if uncertainty_head:  # starts at variance e^-4 = 0.018 per dimension, about a one-step error
            self.logvar_head = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, latent_dim))
            nn.init.zeros_(self.logvar_head[2].weight)
            nn.init.constant_(self.logvar_head[2].bias, -4.0)

    def attention_mask(self, frame_valid: torch.Tensor) -> torch.Tensor:
        """(B, F) bool -> (B, 1, F*N, F*N) bool: True where a query token may attend a key."""
        f = frame_valid.shape[1]
        frame = torch.arange(f, device=frame_valid.device)
        causal = frame[:, None] >= frame[None, :]  # query frame >= key frame
        allowed = causal[None] & (frame_valid[:, None, :] | torch.eye(f, dtype=torch.bool,
                                                                       device=frame.device)[None])
        n = self.n_patches
        return allowed.repeat_interleave(n, 1).repeat_interleave(n, 2)[:, None]

    def forward(self, z: torch.Tensor, actions: torch.Tensor, frame_valid: torch.Tensor | None = None,
                grip_feats: torch.Tensor | None = None, with_logvar: bool = False):
        """z (B, F, N, D), actions (B, F, A) normalised, frame_valid (B, F), grip_feats (B, F, N, G)
        per-patch action features (when built with grip_features) -> (B, F, N, D), and with
        ``with_logvar`` the predicted log-variances (B, F, N, D) too.

        F <= n_history; the F frames take the last F temporal positions (the newest frame is
        always at position n_history - 1, exactly as in training windows).
        """
        b, f, n, _ = z.shape
        if f > self.n_history or n != self.n_patches:
            raise ValueError(f"dynamics got {f} frames x {n} patches; built for <= {self.n_history} x {self.n_patches}")
        if frame_valid is None:  # all frames real: one mask shared by the whole batch
            frame_valid = torch.ones(1, f, dtype=torch.bool, device=z.device)
        if self.first_anchored:  # position = real frames before this one (padding sits in front)
            pos = self.temporal_pos[0, (frame_valid.long().cumsum(1) - 1).clamp_min(0)]  # (B|1, F, 1, W)
        else:
            pos = self.temporal_pos[:, self.n_history - f:]
        x = self.embed(z, actions, grip_feats, pos).reshape(b, f * n, -1)
        mask = self.attention_mask(frame_valid)
        for block in self.blocks:
            x, _ = block(x, mask)
        return self.predict(z, x, with_logvar)

    def embed(self, z, actions, grip_feats, pos) -> torch.Tensor:
        x = self.latent_in(z) + self.spatial_pos + pos + self.action_encoder(actions)[:, :, None]
        return x + self.grip_encoder(grip_feats) if self.grip_encoder is not None else x

    def predict(self, z: torch.Tensor, x: torch.Tensor, with_logvar: bool = False):
        h = self.norm(x)
        out = self.head(h).reshape(z.shape)
        mean = z + out if self.predict_delta else out
        if not with_logvar:
            return mean
        if self.logvar_head is None:
            raise ValueError("dynamics built without uncertainty_head: no variance to return")
        return mean, self.logvar_head(h.detach()).reshape(z.shape).clamp(-15.0, 5.0)

    def step(self, z: torch.Tensor, actions: torch.Tensor, past: list | None = None,
             grip_feats: torch.Tensor | None = None, with_logvar: bool = False) -> tuple:
        """One more real frame: z (B, 1, N, D), actions (B, 1, A), past = the key/value list this
        returned for the earlier frames (None for the first) -> (prediction (B, 1, N, D), the list
        with this frame's keys and values added; with ``with_logvar``: prediction, log-variance, list).
        The same outputs as forward() on all the frames."""
        t = 0 if past is None else past[0][0].shape[2] // self.n_patches
        if not self.first_anchored or t >= self.n_history:
            raise ValueError(f"dynamics.step: frame {t} of a model with n_history={self.n_history}, "
                             f"first_anchored={self.first_anchored}; use forward()")
        x = self.embed(z, actions, grip_feats, self.temporal_pos[:, t : t + 1]).flatten(1, 2)
        kv = []
        for i, block in enumerate(self.blocks):
            x, layer_kv = block(x, None, None if past is None else past[i])
            kv.append(layer_kv)
        out = self.predict(z, x, with_logvar)
        return (*out, kv) if with_logvar else (out, kv)
