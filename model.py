"""
GaussianDream++ policy at teaching scale (paper Sec. 3).

A PaliGemma-style prefix [image tokens, language tokens, World State Tokens Z^S, World Prediction Tokens Z^P] runs
through a bidirectional transformer (Eq. 2, eq:world_backbone). A pi0/pi0.5-style flow-matching Action Expert with its
own, smaller weights attends to that prefix layer by layer and turns a robot-state token and noisy action tokens into a
velocity (Eq. 3, eq:world_conditioned_action). During training only, the World Representation Head decodes H^S into a
dense pixel-aligned field of 3D Gaussians, the Current World G_t, and H^P into Future Worlds G_{t+h} that move the same
Gaussians (Eqs. 4-8 and 11-13). Rendering and losses live in splat.py / losses.py; `deploy()` drops the head.
`load_checkpoint` and `Policy.from_checkpoint` rebuild a trained policy from a file written by train.py.

Conventions: images float (B,V,3,H,W) in [0, 1], views (agentview, wrist); K (B,V,3,3) in pixels and viewmat (B,V,4,4)
world-to-camera, OpenCV axes, as sim.py makes them; Gaussians in the world frame, metres, quaternions wxyz. This file
imports torch only: it knows nothing of MuJoCo.
"""
import dataclasses
import hashlib
import math
import os
import re
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

VARIANTS = ("pi05", "tokens", "current", "uncoupled", "coupled", "full")
PAD, UNK = "<pad>", "<unk>"


@dataclass
class ModelConfig:
    variant: str = "full"           # one of VARIANTS: which ablation row of the paper's Table (structure only)
    deployed: bool = False          # True once deploy() has dropped the World Representation Head
    image_size: int = 64            # H = W of each view, pixels
    n_views: int = 2                # views, ordered ("agentview", "wrist")
    state_dim: int = 4              # robot state: gripper xyz (m) + finger gap (m)
    action_dim: int = 4             # action: delta xyz (m per step) + gripper command in [-1, 1]
    chunk: int = 8                  # H_a, actions per predicted chunk
    d_model: int = 128              # backbone width
    n_layers: int = 4               # transformer layers (backbone and expert alike, so attention can be joint)
    n_heads: int = 4                # attention heads (shared by backbone and expert)
    head_dim: int = 32              # width of one head (shared by backbone and expert)
    d_expert: int = 64              # Action Expert width
    mlp_ratio: int = 4              # MLP hidden width / model width
    init_std: float = 0.02          # std of the normal init of linear layers, embeddings and learned tokens
    stem_channels: int = 32         # channels of the conv stem
    stem_layers: int = 4            # stride-2 3x3 convs in the stem: image_size / 2**stem_layers tokens per side
    vocab: tuple = (PAD, UNK)       # word vocabulary (Tokenizer.build), index 0 pad, 1 unk
    max_text_len: int = 16          # most word tokens (longer instructions truncated); a batch pads to its longest
    n_state_tokens: int = 16        # N_s World State Tokens, a perfect square; with N_p 20 of 60 tokens (8 words)
    n_pred_tokens: int = 4          # N_p World Prediction Tokens, one per horizon slot
    horizons: tuple = (2, 4, 6, 8)  # prediction horizons in control steps, len == n_pred_tokens
    field_size: int = 16            # Gaussians per view side, pixel-aligned with the image
    field_dim: int = 64             # channels C of the Gaussian feature field F^G
    target_readout: bool = False    # the words predict where the named object and plate are (a grounding loss)
    depth_init: float = 1.0         # metres, bar D_t where H_geo's depth output is 0 (a softplus of it)
    scale_log_range: float = 3.0    # Gaussian scale = one field-pixel footprint * exp(+-scale_log_range * tanh(.))
    flow_steps: int = 10            # Euler steps of the flow-matching sampler
    time_beta: tuple = (1.5, 1.0)   # flow time t ~ Beta(a, b) during training (pi0)
    time_eps: float = 0.001         # t = Beta * (1 - time_eps) + time_eps, keeps t away from 0
    min_period: float = 4e-3        # shortest period of the sinusoidal time / slot embedding (pi0)
    max_period: float = 4.0         # longest period of the sinusoidal time / slot embedding (pi0)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; valid variants: {', '.join(VARIANTS)}")
        self.vocab, self.horizons, self.time_beta = tuple(self.vocab), tuple(self.horizons), tuple(self.time_beta)
        grid = max(1, math.isqrt(self.n_state_tokens))
        up = self.field_size // grid
        for ok, rule in ((grid * grid == self.n_state_tokens, "n_state_tokens must be a perfect square"),
                         (len(self.horizons) == self.n_pred_tokens, "horizons needs one entry per n_pred_tokens"),
                         (up * grid == self.field_size and up & (up - 1) == 0,
                          "field_size must be sqrt(n_state_tokens) times a power of 2"),
                         (self.image_size % 2 ** self.stem_layers == 0, "image_size must divide by 2**stem_layers"),
                         (any(self.image_size == self.field_size * 2 ** k for k in range(1, self.stem_layers + 1)),
                          "image_size must be field_size * 2**k, k in 1..stem_layers (f^img is a stem map)"),
                         (self.vocab[:2] == (PAD, UNK), "vocab must start with (pad, unk)"),
                         (self.n_layers >= 2 or not self.target_readout,
                          "target_readout needs n_layers >= 2 (it reads the words after they saw the image)")):
            if not ok:
                raise ValueError(rule)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if type(value) is int and value <= 0:
                raise ValueError(f"{f.name} must be an integer > 0, got {value}")
            if type(value) is float and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{f.name} must be a finite number > 0, got {value}")
        if not (self.time_eps < 1 and self.min_period < self.max_period):
            raise ValueError("need time_eps < 1 and min_period < max_period")
        if len(self.time_beta) != 2 or min(self.time_beta) <= 0 or min(self.horizons) < 1:
            raise ValueError(f"time_beta must be two numbers > 0 and horizons >= 1, got {self.time_beta}, "
                             f"{self.horizons}")

    @property
    def has_world_tokens(self):
        return self.variant != "pi05"

    @property
    def has_head(self):
        return self.variant in ("current", "uncoupled", "coupled", "full") and not self.deployed

    @property
    def has_future(self):
        return self.variant in ("uncoupled", "coupled", "full")

    @property
    def gating(self):
        """Static-dynamic factorization: the motion gate m and, in losses.py, L_stat. Only `full` has it; `coupled`
        is the residual future with neither (m = 1)."""
        return self.variant == "full"


class Tokenizer:
    """Word-level tokenizer. Teaching scale: stands in for Gemma's SentencePiece."""

    def __init__(self, vocab, max_len):
        self.index = {w: i for i, w in enumerate(vocab)}
        self.max_len = max_len

    @staticmethod
    def words(text):
        return re.sub(r"[^\w\s]", " ", text.lower()).split()

    @staticmethod
    def build(instructions):
        return (PAD, UNK) + tuple(sorted({w for s in instructions for w in Tokenizer.words(s)}))

    def encode(self, texts):
        """Word ids (B, L) padded to the batch's longest instruction, L <= max_len (more padding would only add
        tokens that no query attends to), and the mask (B, L), True where a real word."""
        words = [Tokenizer.words(text)[: self.max_len] for text in texts]
        ids = torch.zeros(len(texts), max([1, *map(len, words)]), dtype=torch.long)  # (B, L), 0 = pad
        for b, w in enumerate(words):
            ids[b, : len(w)] = torch.tensor([self.index.get(x, 1) for x in w], dtype=torch.long)
        return ids, ids != 0


def sinusoid(x, dim, min_period, max_period):
    """(...,) -> (..., dim) sine-cosine embedding of a scalar (pi0's posemb_sincos)."""
    period = min_period * (max_period / min_period) ** torch.linspace(0, 1, dim // 2, device=x.device, dtype=x.dtype)
    angle = 2 * math.pi * x[..., None] / period  # (..., dim/2)
    return torch.cat([angle.sin(), angle.cos()], -1)


def grid_sincos(g, dim):
    """(g*g, dim) fixed 2D sine-cosine position embedding of a g x g grid (ViT/MAE): half the channels encode
    the row, half the column. Fixed, so that "where" is readable from the first step of training."""
    assert dim % 4 == 0, "grid_sincos needs a width divisible by 4"
    pos = torch.arange(g, dtype=torch.float32) / g
    row, col = (sinusoid(x, dim // 2, 1 / g, 2.0) for x in torch.meshgrid(pos, pos, indexing="ij"))  # periods 1/g..2
    return torch.cat([row, col], -1).flatten(0, 1)


def camera_rays(K, viewmat, h, w, image_size):
    """World-frame rays of an h x w grid of cells over each view's image: cell (r, c) looks through the centre of
    image pixel (r * s + s // 2, c * s + s // 2), s = image_size / h, so that pixel's exact depth and 3D flow
    supervise it. Returns origins (B,V,1,1,3) and directions (B,V,h,w,3), one unit = one metre of camera z."""
    s = image_size // h
    assert s * h == image_size and image_size // w == s, "the field must tile the image"
    rows = torch.arange(h, device=K.device, dtype=K.dtype) * s + s // 2 + 0.5
    cols = torch.arange(w, device=K.device, dtype=K.dtype) * s + s // 2 + 0.5
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # (h, w, 3) homogeneous pixel centres
    cam = pix @ torch.linalg.inv(K)[:, :, None].transpose(-1, -2)  # (B, V, h, w, 3) camera frame
    c2w = torch.linalg.inv(viewmat)[:, :, None]  # (B, V, 1, 4, 4) camera-to-world
    return c2w[..., None, :3, 3], (cam / cam[..., 2:]) @ c2w[..., :3, :3].transpose(-1, -2)


def at_gaussians(x, s):
    """x (..., H, W) at the pixel of each field cell's Gaussian (camera_rays): (..., H/s, W/s), entry (r, c) being
    pixel (r * s + s // 2, c * s + s // 2); numpy arrays or tensors."""
    return x[..., s // 2::s, s // 2::s]


def unproject(depth, K, viewmat, image_size):
    """Field pixel (r, c) of view v at camera-z depth -> world point. depth (B,V,h,w) -> (B,V,h,w,3).
    Eq. 7 (eq:depth_unprojection)"""
    origin, direction = camera_rays(K, viewmat, *depth.shape[-2:], image_size)  # (B,V,1,1,3), (B,V,h,w,3)
    return origin + depth[..., None] * direction


class Block(nn.Module):
    """Pre-norm transformer layer. The backbone's has plain RMSNorm; the expert's (adaptive) has adaRMSNorm on the
    flow time (pi0.5: scale, shift and a residual gate) and also attends to the backbone's keys and values of the
    same layer, which the backbone never attends back to."""

    def __init__(self, cfg, width, adaptive):
        super().__init__()
        inner = cfg.n_heads * cfg.head_dim
        self.n_heads = cfg.n_heads
        self.norm1 = nn.RMSNorm(width, elementwise_affine=not adaptive)
        self.qkv = nn.Linear(width, 3 * inner, bias=False)
        self.proj = nn.Linear(inner, width, bias=False)
        self.norm2 = nn.RMSNorm(width, elementwise_affine=not adaptive)
        self.mlp = nn.Sequential(nn.Linear(width, cfg.mlp_ratio * width), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.mlp_ratio * width, width))
        self.mod = nn.Linear(width, 6 * width) if adaptive else None

    def forward(self, x, mask, cond=None, prefix_kv=None, keep=None):
        """x (B, L, width) -> (B, L', width) and this layer's (k, v); prefix_kv: the backbone's (k, v) of the same
        layer, which the expert's queries attend to beside its own. keep: only the last `keep` tokens' outputs are
        computed (L' = keep; default all): every token still gives its keys and values."""
        s1, b1, g1, s2, b2, g2 = (0, 0, 1, 0, 0, 1) if self.mod is None else self.mod(cond)[:, None].chunk(6, -1)
        qkv = self.qkv(self.norm1(x) * (1 + s1) + b1).unflatten(-1, (3, self.n_heads, -1))  # (B, L, 3, h, hd)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, h, L, hd)
        kv = (k, v)
        if keep is not None:  # the other tokens' outputs are never read: no attention or MLP for them
            first = x.shape[1] - keep
            q, x = q[:, :, first:], x[:, first:]
        if prefix_kv is not None:
            k, v = torch.cat([prefix_kv[0], k], 2), torch.cat([prefix_kv[1], v], 2)  # (B, h, Lp + L, hd)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])  # (B, h, L', hd)
        x = x + g1 * self.proj(a.transpose(1, 2).flatten(2))
        x = x + g2 * self.mlp(self.norm2(x) * (1 + s2) + b2)
        return x, kv


class Encoded(NamedTuple):
    """What Backbone.forward returns."""
    hidden: torch.Tensor  # (B, keep, d) final hidden states of the prefix's last `keep` tokens (default all Lp)
    kv: list  # per layer (k, v), each (B, h, Lp, hd): what the expert reads
    mask: torch.Tensor  # (B, Lp) key padding mask, True = attend
    img_feat: torch.Tensor  # (B, V, c, f, f) f^img, the stem's map at the field's resolution
    text: torch.Tensor  # (B, d) mean state of the words entering the last layer (the read-out's input), or None


class Backbone(nn.Module):
    """The "PaliGemma" prefix encoder (Eq. 2, eq:world_backbone). Teaching scale: a small transformer trained from
    scratch stands in for Gemma-2B, a strided conv stem (RGB plus x, y coordinate planes, CoordConv) for SigLIP; fixed
    2D sin-cos positions for the image tokens, learned ones for the words; no pretrained weights."""

    def __init__(self, cfg):
        super().__init__()
        d, c, g = cfg.d_model, cfg.stem_channels, cfg.image_size // 2 ** cfg.stem_layers
        convs = [m for i in range(cfg.stem_layers) for m in (nn.Conv2d(5 if i == 0 else c, c, 3, 2, 1), nn.GELU())]
        self.stem = nn.Sequential(*convs, nn.Conv2d(c, d, 1))  # shared by all views; input RGB + (x, y) planes
        # f^img for H_app, one cell per Gaussian (a token is 16 px wide, a cube 4-5 px): fine_end indexes the stem's
        # layers, where its (stride-2 conv, GELU) pairs have brought the image to the field's resolution
        self.fine_end = 2 * int(math.log2(cfg.image_size // cfg.field_size))
        ramp = torch.linspace(-1, 1, cfg.image_size)
        self.register_buffer("coords", torch.stack(torch.meshgrid(ramp, ramp, indexing="xy")), False)  # (2, H, W)
        self.stem_norm = nn.RMSNorm(d)  # content and position enter on the same scale
        self.register_buffer("img_pos", grid_sincos(g, d), False)  # (g*g, d) fixed 2D position embedding
        self.view_emb = nn.Parameter(torch.randn(cfg.n_views, d) * cfg.init_std)
        self.text_emb = nn.Embedding(len(cfg.vocab), d)
        self.text_pos = nn.Parameter(torch.randn(cfg.max_text_len, d) * cfg.init_std)
        self.layers = nn.ModuleList(Block(cfg, d, adaptive=False) for _ in range(cfg.n_layers))
        self.norm = nn.RMSNorm(d)

    def forward(self, rgb, ids, text_mask, tokens=None, read_words=False, keep=None):
        """The Encoded prefix of the images, the words and the world tokens Z^S, Z^P; its `text` only if read_words.
        keep: the final states of the prefix's last `keep` tokens only (default all): the expert reads every layer's
        K/V, so only the head (H^S, H^P: the last tokens) and the probes read final states."""
        B, V = rgb.shape[:2]
        pix = torch.cat([rgb.flatten(0, 1) * 2 - 1, self.coords.expand(B * V, -1, -1, -1)], 1)  # (B*V, 5, H, W)
        pix = pix.contiguous(memory_format=torch.channels_last)  # speed only: oneDNN's faster layout for the convs
        mid = self.stem[:self.fine_end](pix)  # (B*V, c, f, f) f^img
        feat = self.stem[self.fine_end:](mid).unflatten(0, (B, V))  # (B, V, d, g, g)
        img = self.stem_norm(feat.flatten(3).transpose(2, 3)) + self.img_pos + self.view_emb[:V, None]  # (B,V,g*g,d)
        x = [img.flatten(1, 2), self.text_emb(ids) + self.text_pos[:ids.shape[1]]]  # (B, V*g*g, d), (B, L, d)
        words = slice(x[0].shape[1], x[0].shape[1] + ids.shape[1])  # where the word tokens sit in the prefix
        mask = [torch.ones(B, x[0].shape[1], dtype=torch.bool, device=rgb.device), text_mask]
        if tokens is not None:
            x.append(tokens)  # (B, N_s + N_p, d)
            mask.append(torch.ones(B, tokens.shape[1], dtype=torch.bool, device=rgb.device))
        x, mask = torch.cat(x, 1), torch.cat(mask, 1)  # (B, Lp, d), (B, Lp)
        kv, real, text = [], text_mask[..., None].to(rgb.dtype), None  # real (B, L, 1)
        for i, block in enumerate(self.layers):
            if read_words and i == len(self.layers) - 1:
                text = (x[:, words] * real).sum(1) / real.sum(1).clamp(min=1)  # (B, d) words entering the last layer
            x, kv_l = block(x, mask, keep=keep if i == len(self.layers) - 1 else None)
            kv.append(kv_l)  # bidirectional over the prefix
        return Encoded(self.norm(x), kv, mask, mid.unflatten(0, (B, V)), text)


class WorldTokens(nn.Module):
    """Z^S and Z^P (Eq. 1, eq:world_tokens). State tokens: one learned token per cell of a sqrt x sqrt grid over the
    agentview image, plus a calibrated ray embedding: the world-frame Pluecker ray through the cell centre, through an
    MLP (the paper says "calibrated spatial and ray embeddings"; Pluecker coordinates are this code's choice). Only the
    agentview's rays are embedded; the head decodes the wrist's field from the same grid (WorldHead.forward). Prediction
    tokens: one learned token per horizon slot plus a fixed sinusoidal embedding of that horizon."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.state = nn.Parameter(torch.randn(cfg.n_state_tokens, cfg.d_model) * cfg.init_std)  # (N_s, d)
        self.ray_mlp = nn.Sequential(nn.Linear(6, cfg.d_model), nn.GELU(), nn.Linear(cfg.d_model, cfg.d_model))
        self.pred = nn.Parameter(torch.randn(cfg.n_pred_tokens, cfg.d_model) * cfg.init_std)  # (N_p, d)
        h = torch.tensor(cfg.horizons, dtype=torch.float32)
        self.register_buffer("slot", sinusoid(h / h.max(), cfg.d_model, cfg.min_period, cfg.max_period), False)

    def forward(self, K, viewmat):
        B, g = K.shape[0], math.isqrt(self.cfg.n_state_tokens)
        origin, direction = camera_rays(K[:, :1], viewmat[:, :1], g, g, self.cfg.image_size)  # agentview
        direction = F.normalize(direction[:, 0].flatten(1, 2), dim=-1)  # (B, N_s, 3) unit, world frame
        origin = origin[:, 0, 0].expand_as(direction)  # (B, N_s, 3) camera centre
        ray = torch.cat([direction, torch.cross(origin, direction, dim=-1)], -1)  # (B, N_s, 6) Pluecker
        z_s = self.state + self.ray_mlp(ray)  # (B, N_s, d)
        z_p = (self.pred + self.slot).expand(B, -1, -1)  # (B, N_p, d)
        return torch.cat([z_s, z_p], 1)  # (B, N_s + N_p, d)


class ActionExpert(nn.Module):
    """pi0/pi0.5 Action Expert (Eq. 3, eq:world_conditioned_action): a robot-state token and H_a noisy action tokens;
    each layer's queries attend to [backbone K/V of that layer, expert K/V], so it never reads the backbone's final
    H^S/H^P (the backbone's last block output and final norm serve the head and the probes). World tokens reach it
    only through this attention: no world-to-action projector. Teaching scale: width d_expert, not pi0's 300M Gemma."""

    def __init__(self, cfg):
        super().__init__()
        de = cfg.d_expert
        self.cfg = cfg
        self.state_in = nn.Linear(cfg.state_dim, de)
        self.action_in = nn.Linear(cfg.action_dim, de)
        self.pos = nn.Parameter(torch.randn(1 + cfg.chunk, de) * cfg.init_std)  # (1 + H_a, de)
        self.time_mlp = nn.Sequential(nn.Linear(de, de), nn.SiLU(), nn.Linear(de, de), nn.SiLU())
        self.layers = nn.ModuleList(Block(cfg, de, adaptive=True) for _ in range(cfg.n_layers))
        self.norm = nn.RMSNorm(de, elementwise_affine=False)
        self.final_mod = nn.Linear(de, 2 * de)
        self.out = nn.Linear(de, cfg.action_dim)

    def forward(self, state, x_t, t, kv, prefix_mask):
        B = x_t.shape[0]
        cond = self.time_mlp(sinusoid(t, self.cfg.d_expert, self.cfg.min_period, self.cfg.max_period))  # (B, de)
        x = torch.cat([self.state_in(state)[:, None], self.action_in(x_t)], 1) + self.pos  # (B, 1 + H_a, de)
        # The suffix attends bidirectionally, so the state token also reads the noisy actions (pi0 masks that: its
        # state token sees the prefix and itself only); the velocity is read from the action tokens alone.
        mask = torch.cat([prefix_mask, torch.ones(B, x.shape[1], dtype=torch.bool, device=x.device)], 1)
        for block, kv_l in zip(self.layers, kv):
            x, _ = block(x, mask, cond, kv_l)
        scale, shift = self.final_mod(cond)[:, None].chunk(2, -1)  # (B, 1, de) each
        return self.out(self.norm(x[:, 1:]) * (1 + scale) + shift)  # (B, H_a, A)


class GaussianDecoder(nn.Module):
    """H_geo and H_app (Eq. 6, eq:gaussian_attributes) on a feature field: one Gaussian per field pixel, centre
    unprojected from its metric depth (Eq. 7, eq:depth_unprojection), flattened in (view, row, col) order."""

    def __init__(self, cfg):
        super().__init__()
        C = cfg.field_dim
        self.cfg = cfg
        self.geo = nn.Sequential(nn.Conv2d(C, C, 3, padding=1), nn.GELU())  # F^G -> F^geo
        self.geo_out = nn.Conv2d(C, 1 + 3 + 4 + 1, 1)  # depth, scale, quaternion, opacity
        self.app = nn.Sequential(nn.Conv2d(2 * C, C, 1), nn.GELU(), nn.Conv2d(C, 4 * 3, 1))  # degree-1 SH, RGB

    def forward(self, field, img_feat, K, viewmat):
        cfg, (B, V) = self.cfg, field.shape[:2]
        f_geo = self.geo(field.flatten(0, 1))  # (B*V, C, f, f)
        raw = self.geo_out(f_geo).unflatten(0, (B, V)).permute(0, 1, 3, 4, 2)  # (B, V, f, f, 9)
        d_raw, s_raw, q_raw, o_raw = raw.split([1, 3, 4, 1], -1)
        # softplus: positive, linear far out, no floor above the wrist's nearest cells (results/README.md)
        depth = F.softplus(d_raw[..., 0] + math.log(math.expm1(cfg.depth_init)))  # (B, V, f, f) metres, > 0
        focal = (K[..., 0, 0] + K[..., 1, 1]) / 2  # (B, V) pixels
        # a field pixel's footprint at that depth; not detached, so a Gaussian that nears its camera shrinks and
        # covers the same pixels (else L_alpha pulls every Gaussian onto its camera)
        footprint = depth * (cfg.image_size / cfg.field_size) / focal[..., None, None]  # (B, V, f, f) m
        scales = footprint[..., None] * torch.exp(cfg.scale_log_range * torch.tanh(s_raw))  # (B, V, f, f, 3)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], device=raw.device, dtype=raw.dtype)
        quats = F.normalize(q_raw + identity, dim=-1)  # (B, V, f, f, 4) wxyz, identity at init
        app_in = torch.cat([f_geo.detach(), img_feat.flatten(0, 1)], 1)  # sg[F^geo] fused with image features
        sh = self.app(app_in).unflatten(0, (B, V)).permute(0, 1, 3, 4, 2)  # (B, V, f, f, 12)
        means = unproject(depth, K, viewmat, cfg.image_size)  # (B, V, f, f, 3) one world frame for all views
        return {"means": means.reshape(B, -1, 3),  # (B, N, 3), Eq. 8 (eq:current_world)
                "quats": quats.reshape(B, -1, 4),  # (B, N, 4)
                "scales": scales.reshape(B, -1, 3),  # (B, N, 3)
                "opacities": torch.sigmoid(o_raw).reshape(B, -1),  # (B, N)
                "sh": sh.reshape(B, -1, 4, 3),  # (B, N, 4, 3) [DC, 3 degree-1 coefficients] x RGB
                "depth": depth}  # (B, V, f, f)


def per_slot(x, n):
    """(B, ...) -> (B, n, ...): x for each of n horizon slots (expanded, not copied)."""
    return x[:, None].expand(x.shape[0], n, *x.shape[1:])


class WorldHead(nn.Module):
    """World Representation Head W_psi (Eq. 4, eq:world_head), training only: H^S -> G_t, H^P -> G_{t+h}."""

    def __init__(self, cfg):
        super().__init__()
        d, C = cfg.d_model, cfg.field_dim
        self.cfg = cfg
        self.view_emb = nn.Parameter(torch.randn(cfg.n_views, d) * cfg.init_std)
        ups = [m for _ in range(int(math.log2(cfg.field_size // math.isqrt(cfg.n_state_tokens))))
               for m in (nn.Upsample(scale_factor=2), nn.Conv2d(C, C, 3, padding=1), nn.GELU())]
        self.d_state = nn.Sequential(nn.Conv2d(d, C, 1), *ups)  # D_state: (d, grid, grid) -> (C, f, f)
        self.img_proj = nn.Conv2d(cfg.stem_channels, C, 1)  # f^img for H_app
        self.current = GaussianDecoder(cfg)
        if cfg.has_future:
            # e_h: the horizon is encoded twice, here and in Z^P's sinusoid (WorldTokens)
            self.horizon_emb = nn.Parameter(torch.randn(cfg.n_pred_tokens, d) * cfg.init_std)
            self.pred_proj = nn.Linear(d, C)
            if cfg.variant == "uncoupled":
                self.future = GaussianDecoder(cfg)  # each horizon regenerates its own Gaussians (depth on current rays)
            else:  # H_delta (h_delta): pred_proj, field_proj and delta
                self.field_proj = nn.Linear(C, C)
                self.delta = nn.Sequential(nn.GELU(), nn.Linear(C, 3 + cfg.gating))

    def forward(self, h_state, h_pred, img_feat, K, viewmat):
        """H^S (B, N_s, d), H^P (B, N_p, d), f^img (B, V, c, f, f), the cameras of t -> the Current World, a dict of
        its Gaussians "means" (B, N, 3), "quats" (B, N, 4), "scales" (B, N, 3), "opacities" (B, N), "sh" (B, N, 4, 3)
        and "depth" (B, V, f, f), N = V * f * f in (view, row, col) order; with a future, its "future" holds the
        same five keys per horizon slot, (B, N_p, N, ...), and "delta", "gate", "motion" (B, N_p, N, 3 / - / 3): the
        residual delta_mu, the gate m and m * delta_mu (None where the variant has none)."""
        cfg, B, g = self.cfg, h_state.shape[0], math.isqrt(self.cfg.n_state_tokens)
        V, Hn = cfg.n_views, cfg.n_pred_tokens
        # One token grid over the agentview (its rays, WorldTokens) decodes both views' fields: the wrist's field
        # is told apart only by view_emb, not by a ray embedding of its own camera.
        grid = h_state.transpose(1, 2).unflatten(2, (g, g))  # (B, d, g, g), Grid(H^S)
        grid = grid[:, None] + self.view_emb[:, :, None, None]  # (B, V, d, g, g)
        field = self.d_state(grid.flatten(0, 1)).unflatten(0, (B, V))  # (B, V, C, f, f) F^G, Eq. 5 (eq:state_decode)
        # sg[f^img]: f^img is the from-scratch stem the policy itself uses (the paper's is a pretrained encoder);
        # RGB reconstruction must not retrain the policy's only visual features
        img = self.img_proj(img_feat.detach().flatten(0, 1)).unflatten(0, (B, V))  # (B, V, C, f, f)
        gaussians = self.current(field, img, K, viewmat)
        if not cfg.has_future:
            return gaussians
        if cfg.variant == "uncoupled":  # new Gaussians per horizon: no shared primitive has a motion to supervise
            horizon = self.pred_proj(h_pred + self.horizon_emb)  # (B, Hn, C) from H^P_h and e_h
            field_h = field[:, None] + horizon[:, :, None, :, None, None]  # (B, Hn, V, C, f, f)
            fut = self.future(field_h.flatten(0, 1), *(per_slot(x, Hn).flatten(0, 1) for x in (img, K, viewmat)))
            fut = {k: v.unflatten(0, (B, Hn)) for k, v in fut.items() if k != "depth"}  # (B, Hn, N, ...)
            gaussians["future"] = {**fut, "delta": None, "gate": None, "motion": None}
            return gaussians
        delta_mu, gate = self.h_delta(field, h_pred)
        motion = delta_mu if gate is None else gate[..., None] * delta_mu  # (B, Hn, N, 3) m * delta_mu
        # the means move (Eq. 12, eq:future_center), the other attributes are inherited (Eq. 13, eq:future_world)
        gaussians["future"] = {"means": gaussians["means"][:, None] + motion,
                               **{k: per_slot(gaussians[k], Hn) for k in ("quats", "scales", "opacities", "sh")},
                               "delta": delta_mu, "gate": gate, "motion": motion}
        return gaussians

    def h_delta(self, field, h_pred):
        """(delta_mu, m) = H_delta(F^G_i, H^P_h, e_h) (Eq. 11, eq:future_residual): the MLP delta on [F^G_i, H^P_h +
        e_h], its first layer split into field_proj(F^G), once for all horizons, and pred_proj(H^P + e_h). field F^G
        (B, V, C, f, f), h_pred H^P (B, Hn, d) -> delta_mu (B, Hn, N, 3) metres, m (B, Hn, N) in [0, 1], None: m = 1."""
        B, C = field.shape[0], self.cfg.field_dim
        horizon = self.pred_proj(h_pred + self.horizon_emb)[:, :, None]  # (B, Hn, 1, C) from H^P_h and e_h
        cell = self.field_proj(field.permute(0, 1, 3, 4, 2).reshape(B, 1, -1, C))  # (B, 1, N, C) from F^G_i
        y = self.delta(cell + horizon)  # (B, Hn, N, 3 + gating)
        return y[..., :3], torch.sigmoid(y[..., 3]) if self.cfg.gating else None


class Prefix(NamedTuple):
    kv: list  # per layer (k, v), each (B, h, Lp, hd)
    mask: torch.Tensor  # (B, Lp) key padding mask, True = attend
    h_vl: torch.Tensor  # (B, L_img + L_text, d) H^VL, None unless encode(vl=True)
    h_s: torch.Tensor  # (B, N_s, d) H^S, None unless a head reads it (or encode(vl=True))
    h_p: torch.Tensor  # (B, N_p, d) H^P, likewise
    img_feat: torch.Tensor  # (B, V, c, f, f) stem features, f^img
    state: torch.Tensor  # (B, S) normalised robot state
    readout: torch.Tensor  # (B, 2, 3) the read-out object and plate positions, metres; None without target_readout


class Policy(nn.Module):
    """The policy: encode (prefix), velocity (expert), forward (training), sample_actions (inference), deploy."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = Tokenizer(cfg.vocab, cfg.max_text_len)
        self.backbone = Backbone(cfg)
        self.world = WorldTokens(cfg) if cfg.has_world_tokens else None
        self.expert = ActionExpert(cfg)
        self.head = WorldHead(cfg) if cfg.has_head else None
        # Grounding (not in the paper; teaching scale, where nothing pretrained ties words to pixels): (object xyz,
        # plate xyz) of the named task, read from the words; training only, like the head.
        self.target_head = nn.Sequential(nn.RMSNorm(cfg.d_model), nn.Linear(cfg.d_model, 6)) \
            if cfg.target_readout and not cfg.deployed else None
        for name, dim in (("state", cfg.state_dim), ("action", cfg.action_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.apply(self._init)
        zero = [b.mod for b in self.expert.layers] + [self.expert.final_mod]  # adaRMSNorm modulation (pi0.5)
        if self.head is not None and hasattr(self.head, "delta"):
            zero.append(self.head.delta[-1])  # the future residual starts at zero motion
        for m in zero:
            nn.init.zeros_(m.weight), nn.init.zeros_(m.bias)
        for b in self.expert.layers:  # gates open at init: from scratch there is no pretrained expert to protect
            w = b.mod.bias.shape[0] // 6
            nn.init.ones_(b.mod.bias[2 * w:3 * w]), nn.init.ones_(b.mod.bias[5 * w:])  # g1, g2
        if self.world is not None:  # fan-in init, so that the calibrated ray embedding is felt from the first step
            self.world.ray_mlp[0].reset_parameters(), self.world.ray_mlp[2].reset_parameters()

    def _init(self, m):
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=self.cfg.init_std)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)

    def set_normalization(self, state_mean, state_std, action_mean, action_std):
        for name, x in zip(("state_mean", "state_std", "action_mean", "action_std"),
                           (state_mean, state_std, action_mean, action_std)):
            x = torch.as_tensor(x, dtype=torch.float32)
            if name.endswith("std") and not bool((x > 0).all()):
                raise ValueError(f"{name} must be positive, got {x.tolist()}")
            getattr(self, name).copy_(x)

    def encode(self, obs, vl=False):
        """The prefix (Eq. 2, eq:world_backbone): run once per observation; its per-layer K/V are the expert's cache.
        The expert never reads the final states, so they are computed only for the world tokens when a head reads them
        (H^S, H^P; None without a head), and for every token (H^VL too) when vl."""
        ids, text_mask = (x.to(obs["rgb"].device) for x in self.tokenizer.encode(obs["instruction"]))
        tokens = self.world(obs["K"], obs["viewmat"]) if self.world is not None else None  # Z^S, Z^P (B, N_s+N_p, d)
        n_tokens = 0 if tokens is None else tokens.shape[1]
        keep = None if vl else n_tokens if self.head is not None else 0  # the final states anyone reads
        enc = self.backbone(obs["rgb"], ids, text_mask, tokens, read_words=self.target_head is not None, keep=keep)
        h, n_vl = enc.hidden, enc.mask.shape[1] - n_tokens  # h (B, keep or Lp, d); H^VL is the prefix's first n_vl
        h_s = h_p = None
        if n_tokens and keep != 0:
            h_s, h_p = h[:, -n_tokens:].split([self.cfg.n_state_tokens, self.cfg.n_pred_tokens], 1)  # H^S, H^P
        state = (obs["state"] - self.state_mean) / self.state_std  # (B, S)
        readout = None
        if self.target_head is not None:  # (B, 2, 3) metres; the layer outputs decimetres, unit-scale targets
            readout = self.target_head(enc.text).unflatten(1, (2, 3)) / 10
        return Prefix(enc.kv, enc.mask, h[:, :n_vl] if vl else None, h_s, h_p, enc.img_feat, state, readout)

    def velocity(self, prefix, x_t, t):
        """v(x_t, t | prefix), normalised action units. x_t (B, H_a, A), t (B,) -> (B, H_a, A)."""
        return self.expert(prefix.state, x_t, t, prefix.kv, prefix.mask)

    def forward(self, batch, noise=None, time=None, world_index=None):
        """Training forward: flow-matching velocity v and its target u, the read-out positions (target_readout) and
        (with a head) "gaussians", the decoded worlds (WorldHead) of the samples world_index (default all; decoding
        only the samples that will be rendered saves the head's cost)."""
        prefix = self.encode(batch)
        actions = (batch["actions"] - self.action_mean) / self.action_std  # (B, H_a, A)
        noise = torch.randn_like(actions) if noise is None else noise  # (B, H_a, A)
        if time is None:
            a, b = (torch.tensor(x, device=actions.device) for x in self.cfg.time_beta)
            time = torch.distributions.Beta(a, b).sample(actions.shape[:1])  # (B,)
            time = time * (1 - self.cfg.time_eps) + self.cfg.time_eps
        t = time[:, None, None]  # (B, 1, 1)
        x_t = t * noise + (1 - t) * actions  # (B, H_a, A), t = 1 is pure noise
        v = self.velocity(prefix, x_t, time)  # (B, H_a, A)
        gaussians = None
        if self.head is not None:
            rows = torch.arange(len(v), device=v.device) if world_index is None else world_index
            gaussians = self.decode_world(prefix, batch, rows)
        return {"v": v, "u": noise - actions, "gaussians": gaussians, "readout": prefix.readout}

    def decode_world(self, prefix, obs, rows):
        """The World Representation Head on the samples `rows` of obs (training only); prefix = encode(obs)."""
        return self.head(prefix.h_s[rows], prefix.h_p[rows], prefix.img_feat[rows], obs["K"][rows],
                         obs["viewmat"][rows])

    @torch.no_grad()
    def sample_actions(self, obs, noise=None, num_steps=None, prefix=None):
        """Euler integration of the flow from t = 1 (noise) to t = 0 over the cached prefix; raw-unit actions.
        prefix: encode(obs) when already computed (feature_change and attention_shares reuse theirs)."""
        num_steps = num_steps or self.cfg.flow_steps
        prefix = self.encode(obs) if prefix is None else prefix  # prefix K/V computed once, reused by every step
        B = obs["state"].shape[0]
        x = torch.randn(B, self.cfg.chunk, self.cfg.action_dim, device=obs["state"].device) if noise is None else noise
        for i in range(num_steps):
            t = torch.full((B,), 1 - i / num_steps, device=x.device, dtype=x.dtype)
            x = x - self.velocity(prefix, x, t) / num_steps  # dt = -1 / num_steps
        return x * self.action_std + self.action_mean  # (B, H_a, A) raw units

    def deploy(self):
        """A new eval-mode Policy without the training-only heads; the world tokens stay in the prefix."""
        ref = next(self.parameters())
        policy = Policy(dataclasses.replace(self.cfg, deployed=True)).to(ref.device, ref.dtype)
        policy.load_state_dict({k: v for k, v in self.state_dict().items()
                                if not k.startswith(("head.", "target_head."))})
        return policy.eval()

    def param_counts(self):
        parts = {"backbone": self.backbone, "world tokens": self.world, "expert": self.expert, "head": self.head,
                 "target head": self.target_head}
        counts = {k: sum(p.numel() for p in m.parameters()) if m is not None else 0 for k, m in parts.items()}
        return {**counts, "total": sum(counts.values())}

    @classmethod
    def from_checkpoint(cls, ckpt, weights="ema"):
        """The policy a checkpoint dict (load_checkpoint) describes, its vocabulary and normalisation included;
        weights "ema" (for evaluation) or "model" (the raw training weights)."""
        try:
            if set(ckpt["model_config"]) != {f.name for f in dataclasses.fields(ModelConfig)}:
                raise ValueError("its model settings differ from ModelConfig's fields (other code)")
            policy = cls(ModelConfig(**ckpt["model_config"]))
            policy.load_state_dict(ckpt[weights])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(f"checkpoint does not match this code's model: {first}") from e
        return policy


# ------------------------------------------------------------------ plumbing: checkpoint files
CKPT_FORMAT = "gaussiandream-pp-teaching/6"


def load_checkpoint(path, map_location="cpu"):
    """The checkpoint dict train.py wrote, or a ValueError naming the problem. Loaded with weights_only=True:
    a checkpoint holds tensors, numbers, strings, lists and dicts only, so opening one cannot run code."""
    retrain = f"recreate it with: python train.py --out {os.path.dirname(path) or '.'}"
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path}; {retrain}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # corrupt, not a torch file, or objects other than plain data (refused unread)
        raise ValueError(f"checkpoint {path} is corrupt, not a torch file, or holds objects other than tensors "
                         f"and plain data (refused, loading it could run code): {type(e).__name__}; {retrain}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {path} has format {found!r}, this code reads {CKPT_FORMAT!r}; {retrain}")
    return ckpt


def save_checkpoint(path, **ckpt):
    """Write to a temp file, then rename: an interrupted run keeps the last complete checkpoint. Everything in it
    is a tensor, number, string, list or dict, so load_checkpoint can open it with weights_only=True."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    torch.save({"format": CKPT_FORMAT, **ckpt}, tmp)
    os.replace(tmp, path)


def write_policy(ckpt_path, path, **more):
    """The trained policy of ckpt_path as a file to ship: its evaluation weights (the policy's EMA, the head's
    latest, for --visualize) and configs, no optimiser state or raw weights, so far smaller. evaluate.py
    reads it like a checkpoint. more: entries to add (the base's command). Written atomically; returns its SHA-256."""
    ckpt = load_checkpoint(ckpt_path)
    save_checkpoint(path, **{k: ckpt[k] for k in ("model_config", "train_config", "loss_weights", "run", "step",
                                                  "ema")}, **more)
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()
