"""ACT's network (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware"):
a CVAE whose decoder is a DETR-style transformer.

    CVAE encoder (training only): transformer over [CLS, proprio, a_1..a_K] -> (mu, logvar) of z (dim 32)
    encoder:  transformer over [z token, one token per vector observation, image feature tokens]
    decoder:  K learned queries cross-attending to the encoder's output -> K actions

As in DETR and ACT, attention layers are post-norm and positions are added to queries and keys at *every*
layer (not once to the input): learned embeddings for the z and vector tokens, fixed 2-D sines for image
feature tokens, fixed 1-D sines in the CVAE encoder. At test time z = 0. ACT's code builds 7 decoder layers but
uses the first one's output only; ``dec_layers`` defaults to 1, as LeRobot does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def sine_positions_1d(n: int, dim: int) -> Tensor:
    """(n, dim) fixed sinusoids (the transformer paper's table)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.pow(10000.0, -torch.arange(0, dim, 2, dtype=torch.float32) / dim)
    out = torch.zeros(n, dim)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return out


def sine_positions_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> Tensor:
    """(h*w, dim) DETR's normalised 2-D sine embedding: half the channels encode y, half x, each (sin, cos)
    interleaved, positions scaled to (0, 2π]."""
    half = dim // 2
    y = torch.arange(1, h + 1, dtype=torch.float32)[:, None].expand(h, w) / h * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32)[None, :].expand(h, w) / w * 2 * math.pi
    freq = temperature ** (2 * (torch.arange(half, dtype=torch.float32) // 2) / half)

    def embed(v: Tensor) -> Tensor:
        e = v[..., None] / freq  # (h, w, half)
        return torch.stack([e[..., 0::2].sin(), e[..., 1::2].cos()], dim=-1).flatten(-2)

    return torch.cat([embed(y), embed(x)], dim=-1).reshape(h * w, 2 * half)


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, dim))


class EncoderLayer(nn.Module):
    """Post-norm self-attention layer; ``pos`` is added to queries and keys, not to values."""

    def __init__(self, dim: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ff = FeedForward(dim, ff, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor, pad: Tensor | None = None) -> Tensor:
        qk = x + pos
        x = self.norm1(x + self.drop1(self.attn(qk, qk, x, key_padding_mask=pad, need_weights=False)[0]))
        return self.norm2(x + self.drop2(self.ff(x)))


class DecoderLayer(nn.Module):
    """Post-norm: self-attention over the queries, cross-attention to the encoder output, feed-forward."""

    def __init__(self, dim: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ff = FeedForward(dim, ff, dropout)
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))
        self.drops = nn.ModuleList(nn.Dropout(dropout) for _ in range(3))

    def forward(self, tgt: Tensor, memory: Tensor, pos: Tensor, query_pos: Tensor) -> Tensor:
        q = tgt + query_pos
        tgt = self.norms[0](tgt + self.drops[0](self.self_attn(q, q, tgt, need_weights=False)[0]))
        tgt = self.norms[1](tgt + self.drops[1](self.cross_attn(tgt + query_pos, memory + pos, memory, need_weights=False)[0]))
        return self.norms[2](tgt + self.drops[2](self.ff(tgt)))


class ACTNetwork(nn.Module):
    """
    Args:
        vector_dims: vector observation key -> size; each becomes one encoder token.
        proprio_keys: the vector keys the CVAE encoder conditions on (ACT: qpos).
        cameras: camera keys; ``image_backbone`` maps (N, 3, H, W) normalised frames to (N, C, h, w) feature maps,
            ``image_channels`` = C.
        action_dim, chunk_size: A and K.
        hidden, ff, heads, enc_layers, dec_layers, vae_layers, latent_dim, dropout: ACT's sizes (512, 3200, 8, 4,
            1 used of 7, 4, 32, 0.1).
    """

    def __init__(self, vector_dims: Mapping[str, int], proprio_keys: Sequence[str], cameras: Sequence[str], action_dim: int,
                 chunk_size: int = 100, hidden: int = 512, ff: int = 3200, heads: int = 8, enc_layers: int = 4,
                 dec_layers: int = 1, vae_layers: int = 4, latent_dim: int = 32, dropout: float = 0.1,
                 image_backbone: nn.Module | None = None, image_channels: int = 0) -> None:
        super().__init__()
        if not vector_dims and not cameras:
            raise ValueError("ACTNetwork: no observation to condition on")
        unknown = sorted(set(proprio_keys) - set(vector_dims))
        if unknown:
            raise ValueError(f"ACTNetwork: proprio keys {unknown} are not vector observations {sorted(vector_dims)}")
        if cameras and image_backbone is None:
            raise ValueError("ACTNetwork: cameras given without an image backbone")
        self.vector_keys, self.proprio_keys, self.cameras = list(vector_dims), list(proprio_keys), list(cameras)
        self.chunk_size, self.latent_dim, self.hidden = chunk_size, latent_dim, hidden
        proprio_dim = sum(vector_dims[k] for k in self.proprio_keys)
        # CVAE encoder
        self.cls = nn.Embedding(1, hidden)
        self.vae_action = nn.Linear(action_dim, hidden)
        self.vae_proprio = nn.Linear(proprio_dim, hidden) if proprio_dim else None
        n_vae = 1 + (1 if proprio_dim else 0) + chunk_size
        self.register_buffer("vae_pos", sine_positions_1d(n_vae, hidden), persistent=False)
        self.vae_layers = nn.ModuleList(EncoderLayer(hidden, heads, ff, dropout) for _ in range(vae_layers))
        self.to_latent = nn.Linear(hidden, 2 * latent_dim)
        # encoder / decoder
        self.latent_in = nn.Linear(latent_dim, hidden)
        self.vector_in = nn.ModuleDict({k: nn.Linear(d, hidden) for k, d in vector_dims.items()})
        self.token_pos = nn.Embedding(1 + len(self.vector_keys), hidden)
        self.image_backbone = image_backbone
        self.image_in = nn.Conv2d(image_channels, hidden, 1) if cameras else None
        self.enc_layers = nn.ModuleList(EncoderLayer(hidden, heads, ff, dropout) for _ in range(enc_layers))
        self.queries = nn.Embedding(chunk_size, hidden)
        self.dec_layers = nn.ModuleList(DecoderLayer(hidden, heads, ff, dropout) for _ in range(dec_layers))
        self.dec_norm = nn.LayerNorm(hidden)
        self.action_head = nn.Linear(hidden, action_dim)

    def encode_latent(self, proprio: Tensor | None, actions: Tensor, is_pad: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, logvar), each (B, latent_dim), from the action chunk (B, K, A); padded actions are masked out."""
        bsz = actions.shape[0]
        tokens = [self.cls.weight[None].expand(bsz, -1, -1)]
        if self.vae_proprio is not None:
            tokens.append(self.vae_proprio(proprio)[:, None])
        tokens.append(self.vae_action(actions))
        x = torch.cat(tokens, dim=1)
        pad = torch.cat([torch.zeros(bsz, x.shape[1] - actions.shape[1], dtype=torch.bool, device=x.device), is_pad], dim=1)
        for layer in self.vae_layers:
            x = layer(x, self.vae_pos[None], pad)
        mu, logvar = self.to_latent(x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def image_tokens(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised frames (B, 3, H, W) -> tokens (B, n, hidden) and their positions (n, hidden)."""
        feat = self.image_in(self.image_backbone(frames))  # (B, hidden, h, w)
        _, _, h, w = feat.shape
        return feat.flatten(2).transpose(1, 2), sine_positions_2d(h, w, self.hidden).to(feat)

    def forward(self, vectors: Mapping[str, Tensor], images: Mapping[str, Tensor], actions: Tensor | None = None,
                is_pad: Tensor | None = None) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Normalised vector observations (B, D) and frames (B, 3, H, W); with ``actions`` (B, K, A) (training and
        validation) z is sampled from the CVAE encoder, else z = 0. Returns (actions (B, K, A), mu, logvar)."""
        ref = next(iter(vectors.values())) if vectors else next(iter(images.values()))
        bsz = ref.shape[0]
        proprio = torch.cat([vectors[k] for k in self.proprio_keys], dim=-1) if self.proprio_keys else None
        if actions is not None:
            pad = is_pad if is_pad is not None else torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_latent(proprio, actions, pad)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        else:
            mu = logvar = None
            z = ref.new_zeros(bsz, self.latent_dim)
        tokens = [self.latent_in(z)[:, None]] + [self.vector_in[k](vectors[k])[:, None] for k in self.vector_keys]
        pos = [self.token_pos.weight[None].expand(bsz, -1, -1)]
        for cam in self.cameras:
            t, p = self.image_tokens(images[cam])
            tokens.append(t)
            pos.append(p[None].expand(bsz, -1, -1))
        x, pos_all = torch.cat(tokens, dim=1), torch.cat(pos, dim=1)
        for layer in self.enc_layers:
            x = layer(x, pos_all)
        query_pos = self.queries.weight[None].expand(bsz, -1, -1)
        tgt = torch.zeros_like(query_pos)
        for layer in self.dec_layers:
            tgt = layer(tgt, x, pos_all, query_pos)
        return self.action_head(self.dec_norm(tgt)), mu, logvar


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over latent dims and averaged over the batch (ACT's total KLD)."""
    return (-0.5 * (1 + logvar - mu.square() - logvar.exp())).sum(-1).mean()


def act_l1(pred: Tensor, target: Tensor, is_pad: Tensor) -> Tensor:
    """ACT's L1: |pred - target| with padded actions zeroed, averaged over *all* B·K·A entries (ACT and LeRobot
    divide by the full count, padded entries included)."""
    return (F.l1_loss(pred, target, reduction="none") * ~is_pad[..., None]).mean()
