"""Train a GaussianDream++ policy: `python train.py` does the whole job on 2 CPU cores.

The paper's protocol has two stages, and one training loop (`train`) serves both:
- stage 1, run once and shipped (`python train.py --make-base`, the BASE preset): the pi05 architecture trained
  from random weights on 800 pretraining demos, the stand-in for pi0.5's pretrained weights -> results/base/base.pt;
- stage 2, the paper's training (`python train.py`): fine-tune that base on 50 demos a task. `full` adds the fresh
  20 world tokens and the World Representation Head and trains L = L_act + lambda_cur L_cur + lambda_fut L_fut
  (losses.py); `--variant pi05` fine-tunes the same base with L_act alone; every arm sees the same demos, steps,
  augmentation and seed, so two arms differ only in what the paper changes.

A run collects expert demos into data/ if they are missing (sim.collect), loads the base (load_base), trains
(train_step renders a subset of the batch, the horizons and the views each step: the world terms stay exact, just
subsampled), checkpoints atomically to runs/<variant>/ckpt.pt (--resume continues it; a folder that holds another
run is refused unless --overwrite, preflight), then evaluates the deployed policy briefly and writes the
decoded-world figure (evaluate.after_training).

Every field of TrainConfig, model.ModelConfig and losses.LossWeights (as --lambda-<term>) is a flag; --help also
lists --tiny, --bench, --resume and --make-base, and `torchrun --nproc_per_node=2 train.py` runs DDP.
"""
import argparse
import hashlib
import inspect
import io
import math
import os
import re
import shlex
import sys
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

import evaluate
import losses
import model
import sim
import splat


BASE_PATH = "results/base/base.pt"
# SHA-256 of results/base/base.pt, as python train.py --make-base prints it; load_base refuses any other file
BASE_SHA256 = "eda008a9fcee2474dee219539d2195dc227b58cc77f72cdb6538ce313e15f1ea"
AUGMENT = {"crop": 0.95, "rotate_deg": 5.0,                     # agentview only, openpi's crop-resize-rotate
           "brightness": 0.3, "contrast": 0.4, "saturation": 0.5}  # every view


@dataclass
class TrainConfig:
    variant: str = "full"        # model variant, the ablation row: pi05, tokens, current, uncoupled, coupled, full
    base: str = BASE_PATH        # the pretrained base that stage 2 fine-tunes (load_base)
    base_sha256: str = BASE_SHA256  # the base's recorded SHA-256: any other file is refused
    from_scratch: bool = False   # random weights instead of the base (stage 1, and the one-stage findings)
    episodes: int = 200          # expert demos, seeds data_seed.., the seed s doing task s % tasks: 50 a task
    data_seed: int = 0           # first demo seed; evaluation uses 1,000,000+ (test) and 2,000,000+ (validation)
    data_dir: str = ""           # demo cache (git-ignored); default data/demos[_fixed][_<n>tasks], see collect_demos
    camera_jitter: bool = True   # agentview jittered in the demos (sim.CAMERA_JITTER); off: LIBERO's fixed camera
    tasks: int = 4               # the scene's tasks, sim.TASKS[:tasks], chosen by the instruction (evaluation too)
    steps: int = 3000            # optimiser steps
    batch_size: int = 32         # samples per optimiser step
    lr: float = 3e-4             # AdamW peak lr of the base's parts, linear warmup then cosine decay to a tenth
    fresh_lr_scale: float = 10.0  # fine-tuning: peak lr (so weight decay) of the parts the base lacks / lr
    warmup: int = 100            # warmup steps
    weight_decay: float = 0.01   # AdamW weight decay
    grad_clip: float = 1.0       # max gradient norm, of the policy and of the head each on its own
    ema: float = 0.999           # decay of the weight EMA used for evaluation (the head: its latest weights)
    augment: bool = True         # openpi's image augmentation of the policy's input (augment_images)
    render_batch: int = 4        # samples of the batch whose worlds are decoded and rendered each step
    render_horizons: int = 1     # horizon slots rendered each step (drawn at random)
    render_views: int = 1        # camera views rendered each step (drawn at random; the world is shared by both)
    render_size: int = 32        # supervision images are rendered at this size (targets area-downsampled)
    seed: int = 0                # training seed (batches, flow noise, initialisation)
    out: str = ""                # run folder; default runs/<variant>
    device: str = ""             # cpu or cuda; default cuda when present
    eval_episodes: int = 20      # closed-loop standard episodes after training (0: none)
    ckpt_every: int = 250        # steps between checkpoints
    log_every: float = 5.0       # seconds between log lines

    def __post_init__(self):
        if self.variant not in model.VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(model.VARIANTS)}, got {self.variant!r}")
        for name, lo, hi in (("episodes", 1, None), ("data_seed", 0, None), ("tasks", 1, len(sim.TASKS)),
                             ("steps", 1, None), ("batch_size", 1, None), ("warmup", 0, None),
                             ("weight_decay", 0, None), ("ema", 0, 1),
                             ("render_batch", 1, self.batch_size), ("render_horizons", 1, None),
                             ("render_views", 1, None), ("render_size", 1, None), ("seed", 0, None),
                             ("eval_episodes", 0, None), ("ckpt_every", 1, None), ("log_every", 0, None)):
            value = getattr(self, name)
            if not math.isfinite(value) or value < lo or (hi is not None and value > hi):
                want = f">= {lo}" if hi is None else f"in {lo}..{hi}"
                raise ValueError(f"{name} must be {want}, got {value}")
        for name in ("lr", "fresh_lr_scale", "grad_clip"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        if self.device:
            evaluate.check_device(self.device)


# Stage 1, `--make-base`: the pi05 architecture from random weights with the grounding read-out (PaliGemma's
# referring pretraining's stand-in), on demos whose seeds (500,000+) no fine-tuning demo or evaluation uses.
BASE = {"variant": "pi05", "from_scratch": True, "target_readout": True, "episodes": 800, "data_seed": 500_000,
        "steps": 12000, "lr": 1e-3, "warmup": 200, "eval_episodes": 0, "out": "runs/base"}
NEW_PARTS = ("world.", "head.")  # names of the parts a pi05 base lacks: the world tokens and the head


# ------------------------------------------------------------------ one optimiser step
def train_step(policy, opt, demos, cfg, weights, rng, device, shard=None, batch_size=None, render_rng=None,
               rasterize=splat.rasterize):
    """One optimiser step on a random batch drawn from `shard` (demo step indices, default all); the head decodes
    and renders only the first render_batch samples. rng draws the batch and its augmentation, render_rng (default
    rng) the rendered views and horizons, so arms with and without a head can draw the same batches. `policy` may
    be wrapped in DistributedDataParallel; rasterize renders the worlds (losses.render)."""
    core = getattr(policy, "module", policy)                             # the Policy inside a DDP wrapper
    shard = np.arange(demos.n) if shard is None else shard
    idx = shard[rng.integers(0, len(shard), batch_size or cfg.batch_size)]
    keep = cfg.render_batch if core.cfg.has_head else 0
    batch = to_device(demos.policy_batch(idx, rng, cfg.augment, cfg.render_batch), device)
    targets, world_index = {}, None
    if core.cfg.has_head:
        targets = to_device(demos.world_targets(idx[:keep], render_rng or rng, cfg, core.cfg.has_future), device)
        world_index = torch.arange(keep, device=device)
    targets["positions"] = batch["positions"]
    out = policy(batch, world_index=world_index)
    loss, terms = losses.total_loss(out, targets, weights, rasterize)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    clip_gradients(core, cfg.grad_clip)
    opt.step()
    return loss.detach(), terms


def clip_gradients(policy, max_norm):
    """Clip the policy's and the training-only head's gradient norms each on its own: one global norm would let the
    fresh head's motion terms (lambda 10) shrink the policy's step. Its gradient into the backbone is the policy's."""
    head = {id(p) for p in policy.head.parameters()} if policy.head is not None else set()
    for group in ([p for p in policy.parameters() if id(p) not in head],
                  [p for p in policy.parameters() if id(p) in head]):
        if group:
            torch.nn.utils.clip_grad_norm_(group, max_norm)


# ------------------------------------------------------------------ the training loop
def train(cfg, weights, model_fields=None, resume=False, base=None):
    """Train one policy; returns (checkpoint path, trained policy). model_fields: ModelConfig fields to change.
    Stage 2 starts from the base (load_base unless given), stage 1 (--from-scratch) from random weights. resume:
    continue <out>/ckpt.pt as it was configured (only steps and device come from cfg). Under torchrun every rank
    trains on its own shard with batch_size / n_ranks samples; only rank 0 logs and checkpoints."""
    ckpt_path = os.path.join(cfg.out or os.path.join("runs", cfg.variant), "ckpt.pt")
    prior = model.load_checkpoint(ckpt_path) if resume else None
    if prior is not None:
        cfg, weights = resumed_config(prior, cfg, ckpt_path)
    rank, n_ranks, device = distributed(cfg)
    torch.manual_seed(cfg.seed + 100_003 * rank)                         # initialisation; ranks draw apart
    files = collect_demos(cfg, rank, n_ranks)
    if prior is None and not cfg.from_scratch:
        base = base or load_base(cfg.base, cfg.base_sha256)
    mcfg = model_config(cfg, prior, base, files, model_fields or {})
    demos = Demos(files, mcfg.chunk, mcfg.horizons, mcfg.field_size)
    policy = model.Policy(mcfg)
    if prior is None and base is not None:                               # the base's normalisation too
        start = f"the base {cfg.base} ({len(load_base_weights(policy, base))} fresh tensors)"
    else:                                                                # (a resumed run loads its own below)
        start = "random weights"
        policy.set_normalization(*demos.stats())
    policy.to(device).train()                                            # before the optimiser holds its state
    ema = model.Policy(mcfg)
    opt = torch.optim.AdamW(param_groups(policy, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    streams, step = rng_streams(cfg, rank), 0
    if prior is not None:
        streams, step = restore(prior, policy, opt, cfg, rank, n_ranks, device, streams), prior["step"]
        start = f"{ckpt_path} at step {step}"
    net = torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=True) if n_ranks > 1 else policy
    ema.load_state_dict(prior["ema"] if prior is not None else policy.state_dict())  # after DDP's broadcast
    ema.to(device).eval().requires_grad_(False)
    log = print if rank == 0 else silent                                 # only rank 0 logs
    log(f"training {run_label(cfg, mcfg, weights)} on {device} x {n_ranks}, {torch.get_num_threads()} threads, from "
        f"{start}: {len(files)} demos, {policy.param_counts()['total'] / 1e6:.2f}M parameters, {cfg.steps} steps")
    saved, t_log, t_start, start_step = step if prior is not None else None, time.time(), time.time(), step
    while step < cfg.steps:
        t0 = time.time()
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg, group["peak"])
        try:
            loss, terms = train_step(net, opt, demos, cfg, weights, streams["batch"], device,
                                     np.arange(rank, demos.n, n_ranks), cfg.batch_size // n_ranks, streams["render"])
        except FloatingPointError as e:
            last = f"{ckpt_path} (step {saved})" if saved is not None else "none yet"
            raise SystemExit(f"training stopped at step {step + 1}: {e}. Last good checkpoint: {last}") from e
        update_ema(ema, policy, cfg.ema)
        step += 1
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == cfg.steps):
            model.save_checkpoint(ckpt_path, **checkpoint(cfg, mcfg, weights, policy, ema, opt, step, streams, device))
            saved = step
        if time.time() - t_log >= cfg.log_every or step == cfg.steps:
            eta = (time.time() - t_start) / (step - start_step) * (cfg.steps - step)
            log(f"step {step:5d} | loss {loss.item():.4f} | " + " ".join(f"{k} {v:.4f}" for k, v in terms.items())
                + f" | {(time.time() - t0) * 1e3:.0f} ms/step | eta {eta / 60:.1f} min", flush=True)
            t_log = time.time()
    if n_ranks > 1:
        dist.barrier()                                                   # rank 0's checkpoint is complete
        dist.destroy_process_group()
    return ckpt_path, policy


def lr_at(step, cfg, peak):
    """Linear warmup to `peak`, then cosine decay to a tenth of it."""
    if step < cfg.warmup:
        return peak * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def param_groups(policy, cfg):
    """Fine-tuning: the parts the base lacks (NEW_PARTS) learn at fresh_lr_scale x lr; from scratch one lr."""
    params = dict(policy.named_parameters())
    new = {k for k in params if not cfg.from_scratch and k.startswith(NEW_PARTS)}
    return [{"params": [p for k, p in params.items() if k not in new], "peak": cfg.lr},
            {"params": [p for k, p in params.items() if k in new], "peak": cfg.lr * cfg.fresh_lr_scale}]


def update_ema(ema, policy, decay):
    """The evaluation weights: an EMA of the policy's; the head is not deployed, so its copy is its latest."""
    with torch.no_grad():
        for (k, e), p in zip(ema.state_dict().items(), policy.state_dict().values()):
            d = 0.0 if k.startswith("head.") else decay
            e.copy_(e * d + p * (1 - d) if e.is_floating_point() else p)


# ------------------------------------------------------------------ data: demos, batches, world targets
class Demos:
    """All demo steps in memory, and the batches (policy inputs + world supervision targets) drawn from them."""

    def __init__(self, files, chunk, horizons, field_size):
        eps = sim.load_demos(files)
        if not eps:
            raise RuntimeError("no expert demos were collected: the expert failed every episode")
        self.arrays = {k: np.concatenate([e[k] for e in eps]) for k in eps[0] if k != "instruction"}
        self.instructions = sum(([e["instruction"]] * len(e["state"]) for e in eps), [])
        lengths = [len(e["state"]) for e in eps]
        self.last = np.repeat(np.cumsum(lengths) - 1, lengths)          # per step: its episode's last step
        self.chunk, self.horizons, self.field = chunk, np.array(horizons), field_size
        self.n = len(self.last)

    def stats(self):
        """State mean and std, then action mean and std, of every demo step; a std is at least 1e-3."""
        return [torch.tensor(v, dtype=torch.float32) for x in (self.arrays["state"], self.arrays["action"])
                for v in (x.mean(0), np.maximum(x.std(0), 1e-3))]

    def policy_batch(self, idx, rng, augment, plain=0):
        """Policy inputs for steps idx, with openpi's augmentation when `augment` (augment_images; the first `plain`
        keep their geometry). world_targets stay un-augmented: the head decodes the world, not the augmentation."""
        A = self.arrays
        steps = np.minimum(idx[:, None] + np.arange(self.chunk), self.last[idx][:, None])  # past the end: the
        rgb = torch.from_numpy(A["rgb"][idx]).permute(0, 1, 4, 2, 3).float() / 255  # resting frame's hold
        K, viewmat = torch.from_numpy(A["K"][idx]), torch.from_numpy(A["viewmat"][idx])  # (B, V, 3, 3), (B, V, 4, 4)
        if augment:
            rgb, K, viewmat = augment_images(rgb, K, viewmat, rng, plain)
        return {"rgb": rgb, "state": torch.from_numpy(A["state"][idx]),
                "instruction": [self.instructions[i] for i in idx],
                "K": K, "viewmat": viewmat, "actions": torch.from_numpy(A["action"][steps]),
                "positions": torch.from_numpy(A["target"][idx])}

    def images(self, idx, views, size):
        """Targets of views (Vr,) at render size, flattened to M*Vr images: rgb (M*Vr,3,S,S), depth and valid
        (M*Vr,1,S,S), K scaled to S (M*Vr,3,3), viewmat (M*Vr,4,4)."""
        H = self.arrays["rgb"].shape[2]
        A = {k: self.arrays[k][idx][:, views] for k in ("rgb", "valid", "depth", "K", "viewmat")}  # (M, Vr, ...)
        rgb = blocks(torch.from_numpy(A["rgb"]).permute(0, 1, 4, 2, 3).float() / 255, size).mean((-3, -1))
        valid = blocks(torch.from_numpy(A["valid"]), size).all(-1).all(-2)[:, :, None]
        depth = blocks(torch.from_numpy(A["depth"]), size).mean((-3, -1))[:, :, None]  # mixed only where invalid
        K = torch.from_numpy(A["K"]).clone()
        K[..., :2, :] *= size / H                                        # pixel centres stay at (j+0.5, i+0.5)
        out = {"rgb": rgb, "depth": depth, "valid": valid, "K": K, "viewmat": torch.from_numpy(A["viewmat"])}
        return {k: x.flatten(0, 1) for k, x in out.items()}            # (M*Vr, ...)

    def world_targets(self, idx, rng, cfg, future):
        """Current targets for idx, future ones for cfg.render_horizons random slots (Eq. 14, eq:future_render), seen
        from the same cfg.render_views random views; and every view's depth at each Gaussian's pixel (for bar D_t)."""
        A, s = self.arrays, self.arrays["rgb"].shape[2] // self.field
        views = np.sort(rng.choice(A["rgb"].shape[1], cfg.render_views, replace=False))
        targets = {"cur": self.images(idx, views, cfg.render_size)}
        targets["cur"].update({f"gauss_{k}": torch.from_numpy(model.at_gaussians(A[k][idx], s))  # (M, V, f, f)
                               for k in ("depth", "valid")})
        if not future:
            return targets
        slot = np.sort(rng.choice(len(self.horizons), cfg.render_horizons, replace=False))
        th = idx[:, None] + self.horizons[slot]                          # (R, Hr) global step of t+h
        ok = th <= self.last[idx][:, None]                               # inside the episode
        th = np.where(ok, th, idx[:, None])
        per_step = losses.gaussian_flow(A, np.repeat(idx, len(slot)), th.ravel(), s)  # (R*Hr, V, f, f, ...)
        flow, static, supervised = (x.reshape(len(idx), len(slot), -1, *x.shape[4:]) for x in per_step)  # (R,Hr,N,..)
        targets["fut"] = {**self.images(th.ravel(), views, cfg.render_size),
                          "slot": torch.from_numpy(slot), "horizon_valid": torch.from_numpy(ok),
                          "flow": flow, "flow_valid": supervised, "static": static}
        return targets


def augment_images(rgb, K, viewmat, rng, plain=0):
    """openpi's preprocess_observation(train=True), drawn per image: the agentview (view 0) is cropped to 95% at
    a random place, resized back and rotated by up to +-5 degrees about its centre; every view gets a colour
    jitter (torchvision's brightness 0.3, contrast 0.4, saturation 0.5, in that order). rgb (B,V,3,H,W) in [0, 1].

    The crop and rotation are a new pinhole camera, returned with the images so that the world tokens' rays and
    the head's unprojection stay calibrated: the crop scales the focal length by 1/0.95 and moves the principal
    point, the rotation turns the camera about its optical axis (exact for square pixels, fx = fy). The first
    `plain` samples keep their geometry (colour jitter only): each Gaussian of a rendered sample must sit on the
    pixel whose exact flow supervises it. Every sample's draws are made, so the batches of two arms stay equal."""
    B, V, _, H, W = rgb.shape
    s, c = AUGMENT["crop"], W / 2
    corner = torch.from_numpy(rng.uniform(0, (1 - s) * W, (B, 2))).float()[plain:]  # crop's top-left, pixels
    theta = torch.from_numpy(np.deg2rad(rng.uniform(-1, 1, B) * AUGMENT["rotate_deg"])).float()[plain:]
    cos, sin = theta.cos(), theta.sin()
    R = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (B', 2, 2) image rotation
    # Output pixel p samples input pixel corner + s * (c + R^T (p - c)); affine_grid wants it in [-1, 1] units.
    grid_theta = torch.cat([s * R.transpose(1, 2), (2 * corner / W + s - 1)[..., None]], -1)  # (B', 2, 3)
    rgb, K, viewmat = rgb.clone(), K.clone(), viewmat.clone()
    if plain < B:                                                        # some sample to crop and rotate
        grid = F.affine_grid(grid_theta, (len(R), 3, H, W), align_corners=False)
        rgb[plain:, 0] = F.grid_sample(rgb[plain:, 0], grid, mode="bilinear", padding_mode="zeros",
                                       align_corners=False)
        pp = K[plain:, 0, :2, 2]                                         # (B', 2) principal point
        K[plain:, 0, :2, :2] /= s
        K[plain:, 0, :2, 2] = c + (R @ ((pp - corner) / s - c)[..., None])[..., 0]
        roll = torch.eye(4).repeat(len(R), 1, 1)
        roll[:, :2, :2] = R                                              # the camera frame turned about its z axis
        viewmat[plain:, 0] = roll @ viewmat[plain:, 0]
    u = {k: torch.from_numpy(rng.uniform(1 - AUGMENT[k], 1 + AUGMENT[k], (B, V, 1, 1, 1))).float()
         for k in ("brightness", "contrast", "saturation")}             # one factor per image, in this order
    rgb = (rgb * u["brightness"]).clamp(0, 1)
    mean = grayscale(rgb).mean((-2, -1), keepdim=True)
    rgb = ((rgb - mean) * u["contrast"] + mean).clamp(0, 1)
    g = grayscale(rgb)
    return ((rgb - g) * u["saturation"] + g).clamp(0, 1), K, viewmat


def grayscale(rgb):
    """The luma (B,V,1,H,W) of images (B,V,3,H,W), with torchvision's weights."""
    return (rgb * torch.tensor([0.299, 0.587, 0.114])[:, None, None]).sum(2, keepdim=True)


def blocks(x, size):
    """(..., H, W) -> (..., size, H / size, size, W / size): the blocks that an area downsampling to size averages."""
    return x.reshape(*x.shape[:-2], size, x.shape[-2] // size, size, x.shape[-1] // size)


# ------------------------------------------------------------------ plumbing: resume, DDP, setup, base IO, bench, CLI
def rng_streams(cfg, rank):
    """The run's random streams, apart so that arms with and without a head draw the same batches and flow noise:
    "batch" (batches, augmentation), "render" (the head's rendered views and horizons) and torch's global stream
    (flow noise and times), seeded here, after the initialisation, so the fresh parameters' draws do not move it."""
    torch.manual_seed(int(np.random.SeedSequence([cfg.seed, rank, 2]).generate_state(1)[0]))
    return {"batch": np.random.default_rng([cfg.seed, rank, 0]), "render": np.random.default_rng([cfg.seed, rank, 1])}


def checkpoint(cfg, mcfg, weights, policy, ema, opt, step, streams, device):
    """The checkpoint dict: everything that rebuilds the run (model.Policy.from_checkpoint) or continues it
    bit-exactly (--resume: the optimiser and every random stream)."""
    return {"model_config": asdict(mcfg), "train_config": asdict(cfg), "loss_weights": asdict(weights),
            "run": run_label(cfg, mcfg, weights), "model": policy.state_dict(), "ema": ema.state_dict(),
            "optimizer": opt.state_dict(), "step": step,
            "rng": {"numpy": streams["batch"].bit_generator.state, "render": streams["render"].bit_generator.state,
                    "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else None}}


def resumed_config(prior, cfg, ckpt_path):
    """The TrainConfig and LossWeights a checkpoint was trained with; only steps and device come from cfg."""
    if set(prior["train_config"]) != {f.name for f in fields(TrainConfig)}:
        raise ValueError(f"{ckpt_path} was trained by other code (its training settings differ from "
                         f"TrainConfig's fields); retrain without --resume")
    cfg = replace(TrainConfig(**prior["train_config"]), steps=cfg.steps, device=cfg.device)
    return cfg, losses.LossWeights(**prior["loss_weights"])


def restore(prior, policy, opt, cfg, rank, n_ranks, device, streams):
    """Load a checkpoint's weights and optimiser state; returns the random streams to go on with: one process replays
    its saved streams (as if unbroken); under DDP only rank 0's were saved, so each rank starts fresh ones."""
    policy.load_state_dict(prior["model"])
    opt.load_state_dict(prior["optimizer"])
    if n_ranks > 1:
        streams = {"batch": np.random.default_rng([cfg.seed, rank, 0, prior["step"]]),
                   "render": np.random.default_rng([cfg.seed, rank, 1, prior["step"]])}
        torch.manual_seed(int(streams["batch"].integers(2 ** 62)))
        return streams
    rng = prior["rng"]
    streams["batch"].bit_generator.state = rng["numpy"]
    streams["render"].bit_generator.state = rng["render"]
    torch.set_rng_state(rng["torch"])
    if device.type == "cuda" and rng["cuda"] is not None:
        torch.cuda.set_rng_state_all(rng["cuda"])
    return streams


def distributed(cfg):
    """Under torchrun (RANK, WORLD_SIZE, LOCAL_RANK in the environment) join the process group, as nanoGPT does:
    gloo on CPU, nccl on CUDA, one GPU per local rank. Returns (rank, number of ranks, device). train wraps the
    policy in DDP, which broadcasts rank 0's weights, then averages gradients every step; unused parameters are
    allowed (a step whose horizons all fall past the episode's end leaves part of the head without a gradient)."""
    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    n_ranks = int(os.environ.get("WORLD_SIZE", "1"))
    if cfg.batch_size % n_ranks or cfg.render_batch > cfg.batch_size // n_ranks:
        raise ValueError(f"batch_size {cfg.batch_size} must split evenly over the {n_ranks} processes, each with at "
                         f"least render_batch {cfg.render_batch} samples")
    if n_ranks == 1:
        return 0, 1, device
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs; use "
                               f"--nproc_per_node <= {torch.cuda.device_count()} or --device cpu")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=n_ranks)
    return rank, n_ranks, device


def silent(*args, **kwargs):
    """print's stand-in on the ranks that do not log."""


def collect_demos(cfg, rank=0, n_ranks=1, episodes=None):
    """The run's demo files, collected if missing (rank 0 first), a cache folder per camera setting and task set."""
    out_dir = cfg.data_dir or ("data/demos" + ("" if cfg.camera_jitter else "_fixed")
                               + ("" if cfg.tasks == 1 else f"_{cfg.tasks}tasks"))
    if rank > 0:
        dist.barrier()                                                   # until rank 0 has collected them
    files = sim.collect(episodes or cfg.episodes, seed=cfg.data_seed, out_dir=out_dir,
                        camera_jitter=cfg.camera_jitter, tasks=cfg.tasks, verbose=rank == 0)
    if rank == 0 and n_ranks > 1:
        dist.barrier()                                                   # the other ranks now read the cache
    return files


def model_config(cfg, prior, base, files, model_fields):
    """The run's ModelConfig: a resumed checkpoint's; fine-tuning, the base's architecture with this variant's new
    parts (fine_tune_config); from scratch, model_fields with the vocabulary of the demos' instructions."""
    if prior is not None:
        mcfg = model.ModelConfig(**prior["model_config"])
    elif base is not None:
        mcfg = fine_tune_config(base, cfg.variant, model_fields)
    else:
        vocab = model.Tokenizer.build([str(np.load(f)["instruction"]) for f in files])
        mcfg = model.ModelConfig(**{**model_fields, "variant": cfg.variant, "vocab": vocab})
    check_together(cfg, mcfg)
    return mcfg


def check_together(cfg, mcfg):
    """What TrainConfig cannot check alone: the views, rendered horizons and size must exist in model and scene."""
    if mcfg.n_views != len(sim.VIEWS):
        raise ValueError(f"n_views must be {len(sim.VIEWS)} (the scene's views {', '.join(sim.VIEWS)}), "
                         f"got {mcfg.n_views}")
    if cfg.render_views > mcfg.n_views:
        raise ValueError(f"render_views must be in 1..{mcfg.n_views} (the views), got {cfg.render_views}")
    if cfg.render_horizons > mcfg.n_pred_tokens:
        raise ValueError(f"render_horizons must be in 1..{mcfg.n_pred_tokens} (the horizons), "
                         f"got {cfg.render_horizons}")
    if mcfg.image_size % cfg.render_size:
        raise ValueError(f"render_size must divide image_size {mcfg.image_size}, got {cfg.render_size}")


def to_device(obj, device):
    if torch.is_tensor(obj):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: to_device(v, device) for k, v in obj.items()}
    return obj


REMAKE_BASE = "python train.py --make-base"


def load_base(path, sha256):
    """The base (a policy file of the --make-base run, model.write_policy) as a dict, or a ValueError naming the
    problem. The file must hash to sha256, the SHA-256 recorded for it, so a changed or truncated base is refused
    before it is read; it is opened with weights_only=True and holds only tensors and plain data."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no base at {path}; re-make it with: {REMAKE_BASE} (or --from-scratch)")
    with open(path, "rb") as f:
        data = f.read()
    got = hashlib.sha256(data).hexdigest()
    if got != sha256:
        raise ValueError(f"base {path} has SHA-256 {got[:16]}.., not the recorded {sha256[:16] or '(none)'}..: "
                         f"changed or truncated; restore it (git checkout -- {BASE_PATH}), or re-make one "
                         f"({REMAKE_BASE}) and pass the --base and --base-sha256 it prints")
    try:
        base = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:                                               # torch raises several kinds on a bad file
        raise ValueError(f"base {path} is not a torch file this code reads ({type(e).__name__}); re-make it: "
                         f"{REMAKE_BASE}") from e
    if not isinstance(base, dict) or base.get("format") != model.CKPT_FORMAT \
            or set(base["model_config"]) != {f.name for f in fields(model.ModelConfig)}:
        raise ValueError(f"base {path} was made by other code (its format or model settings differ from this "
                         f"code's); re-make it with: {REMAKE_BASE}")
    if "command" not in base:
        raise ValueError(f"{path} is a policy, not a base (no --make-base command in it); make one with: "
                         f"{REMAKE_BASE}")
    return base


def fine_tune_config(base, variant, model_fields):
    """The ModelConfig of a policy fine-tuned from `base`: the base's architecture and vocabulary, with the
    variant's world tokens and head configured by model_fields (which may not change what the base fixes)."""
    own = {*HEAD_ONLY, *TOKENS_ONLY, "target_readout",                # the parts the base lacks, and how the
           "init_std", "flow_steps", "time_beta", "time_eps"}           # fresh ones start, train and sample
    fixed = {k: v for k, v in base["model_config"].items() if k not in {*own, "variant", "deployed"}}
    for k, v in model_fields.items():
        if k in fixed and (tuple(v) if isinstance(v, list) else v) != fixed[k]:
            raise ValueError(f"--{k.replace('_', '-')} is fixed by the base ({fixed[k]}): fine-tuning keeps its "
                             f"architecture; --from-scratch trains another")
    return model.ModelConfig(**{**model_fields, **fixed, "variant": variant})


def load_base_weights(policy, base):
    """Copy the base's EMA weights (and its state/action normalisation) into `policy`. Every tensor of the base
    must fit, except the read-out when the policy has none; the policy's own new parts (world tokens, head) stay
    freshly initialised. Returns the names of those fresh tensors."""
    mine, theirs = policy.state_dict(), base["ema"]
    unused = [k for k in theirs if k not in mine and not (k.startswith("target_head.") and policy.target_head is None)]
    wrong = [k for k in theirs if k in mine and mine[k].shape != theirs[k].shape]
    fresh = [k for k in mine if k not in theirs]
    missing = [k for k in fresh if not k.startswith(NEW_PARTS)]
    if unused or wrong or missing:
        raise ValueError(f"the base does not fit this code's model (unused {unused[:2]}, other shapes {wrong[:2]}, "
                         f"missing {missing[:2]}); re-make it with: {REMAKE_BASE}")
    policy.load_state_dict({k: v for k, v in theirs.items() if k in mine}, strict=False)
    return fresh


# Settings outside the recipe (run_label leaves them out), and those that only a head or the world tokens read
NOT_RECIPE = ("variant", "out", "device", "seed", "data_dir", "eval_episodes", "ckpt_every", "log_every", "base",
              "base_sha256")
HEAD_ONLY = ("render_batch", "render_horizons", "render_views", "render_size", "field_size", "field_dim",
             "depth_init", "scale_log_range")
TOKENS_ONLY = ("n_state_tokens", "n_pred_tokens", "horizons", "fresh_lr_scale")


def run_label(cfg, mcfg, weights):
    """The variant plus what the run changed of the default recipe, e.g. "full no-rgb" or "full (render_views=2)";
    evaluation reports are grouped by it."""
    w0, off = losses.LossWeights(), []
    for name, value in asdict(weights).items():
        if value != getattr(w0, name) and (mcfg.target_readout if name == "target" else mcfg.has_head):
            off.append(f"no-{name}" if value == 0 else f"lambda_{name}={value}")
    unused = {*NOT_RECIPE, "vocab", "variant", *(() if mcfg.has_head else HEAD_ONLY),
              *(() if mcfg.has_world_tokens else TOKENS_ONLY)}                # settings this variant never reads
    m0, t0 = asdict(model.ModelConfig(variant=mcfg.variant)), asdict(TrainConfig())
    more = [f"{k}={v}" for k, v in [*asdict(mcfg).items(), *asdict(cfg).items()]
            if k not in unused and v != {**m0, **t0}[k]]
    return " ".join([cfg.variant, *off]) + (f" ({', '.join(more)})" if more else "")


def bench(cfg, weights, model_fields, variants, steps=20):
    """Parameters, FLOPs and median step time of each variant (a fresh policy, model_fields changed) on up to 40 demos,
    interleaved in one run (the machine may be shared: compare ratios), and the share of the step the FLOPs would
    take at this machine's matmul rate, measured in the same run: the rest is what the arithmetic does not explain."""
    files = collect_demos(cfg, episodes=min(cfg.episodes, 40))
    vocab = model.Tokenizer.build([str(np.load(f)["instruction"]) for f in files])
    runs = {v: model.Policy(model.ModelConfig(**{**model_fields, "variant": v, "vocab": vocab})) for v in variants}
    runs = {v: (policy, torch.optim.AdamW(policy.parameters(), lr=cfg.lr)) for v, policy in runs.items()}
    mcfg = runs[variants[0]][0].cfg
    demos = Demos(files, mcfg.chunk, mcfg.horizons, mcfg.field_size)
    for policy, _ in runs.values():
        policy.set_normalization(*demos.stats())
    rows = {v: (v, splat.rasterize) for v in variants}                   # label: (variant, rasterizer it trains with)
    if "full" in variants:                                               # what the tiled rasterizer buys
        rows["full, dense rasterizer"] = ("full", splat.rasterize_dense)
    rng, times, flops, rate = np.random.default_rng(0), {label: [] for label in rows}, {}, evaluate.matmul_rate()
    for label, (v, rasterize) in rows.items():                           # a first step of each, counting FLOPs
        with FlopCounterMode(display=False) as counter:
            train_step(*runs[v], demos, cfg, weights, rng, torch.device("cpu"), rasterize=rasterize)
        flops[label] = counter.get_total_flops()
    for i in range(steps + 2):                                           # 2 warm-up rounds
        for label, (v, rasterize) in rows.items():
            t0 = time.perf_counter()
            train_step(*runs[v], demos, cfg, weights, rng, torch.device("cpu"), rasterize=rasterize)
            if i >= 2:
                times[label].append(time.perf_counter() - t0)
    base = np.median(times[variants[0]])
    print(f"A {torch.get_num_threads()}-thread 1024^3 float32 matmul here: {rate / 1e9:.0f} GFLOP/s\n\n"
          f"| variant | parameters (M) | GFLOP / step | ms / training step (batch {cfg.batch_size}, median of {steps}) "
          f"| share of the matmul rate | ratio to {variants[0]} |\n|---|---|---|---|---|---|")
    for label, (v, _) in rows.items():
        t = np.median(times[label])
        print(f"| {label} | {runs[v][0].param_counts()['total'] / 1e6:.3f} | {flops[label] / 1e9:.2f} | {t * 1e3:.0f} "
              f"| {flops[label] / rate / t:.2f} | {t / base:.2f} |")


TINY = {"from_scratch": True, "episodes": 2, "steps": 4, "batch_size": 4, "warmup": 1, "render_batch": 2,
        "render_horizons": 2, "eval_episodes": 1, "ckpt_every": 2, "log_every": 0.0, "out": "runs/tiny",  # TrainConfig
        "d_model": 32, "d_expert": 16, "n_layers": 1, "n_heads": 2, "head_dim": 16}  # model.ModelConfig


def field_help(cls):
    """{field: its trailing comment} read from the dataclass's source: the comments are the documentation."""
    return dict(re.findall(r"^\s+(\w+): [^#\n]*#\s*(.*)$", inspect.getsource(cls), re.M))


CONFIGS = ((TrainConfig, "", ()), (model.ModelConfig, "", ("variant", "deployed", "vocab")),
           (losses.LossWeights, "lambda_", ()))


def parse_args(argv=None):
    """(TrainConfig, ModelConfig fields to change, LossWeights, args): defaults, then --make-base, then --tiny,
    then the flags."""
    p = evaluate.Parser(description="Train a GaussianDream++ (teaching scale) policy.",
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for cls, prefix, skip in CONFIGS:
        group, helps = p.add_argument_group(cls.__name__), field_help(cls)
        for f in fields(cls):
            if f.name in skip:
                continue
            kind = type(f.default)                                      # every field has a default
            kw = {"action": argparse.BooleanOptionalAction} if kind is bool else \
                {"nargs": "+", "type": type(f.default[0])} if kind is tuple else {"type": kind}
            group.add_argument("--" + (prefix + f.name).replace("_", "-"), dest=prefix + f.name,
                               default=argparse.SUPPRESS, help=helps.get(f.name, "").replace("%", "%%"), **kw)
    p.add_argument("--make-base", action="store_true", help="stage 1: train the base with the preset " + ", ".join(
        f"{k}={v}" for k, v in BASE.items()) + ", then write it as <out>/base.pt, or --base if given (flags given "
        "still win)")
    p.add_argument("--tiny", action="store_true", help="the smoke preset: " + ", ".join(
        f"{k}={v}" for k, v in TINY.items()) + " (flags given still win)")
    p.add_argument("--resume", action="store_true", help="continue <out>/ckpt.pt as it was configured")
    p.add_argument("--overwrite", action="store_true", help="replace the run (or base) already in <out>")
    p.add_argument("--bench", action="store_true", help="parameters and ms per training step of every variant")
    args = vars(p.parse_args(argv))
    args = {k: tuple(v) if isinstance(v, list) else v for k, v in args.items()}  # tuple fields (nargs="+")
    given = {**(BASE if args["make_base"] else {}), **(TINY if args["tiny"] else {}), **args}
    try:
        cfg = TrainConfig(**{f.name: given[f.name] for f in fields(TrainConfig) if f.name in given})
        model_fields = {f.name: given[f.name] for f in fields(model.ModelConfig) if f.name in given}
        check_together(cfg, model.ModelConfig(**model_fields))
        weights = losses.LossWeights(**{f.name: given["lambda_" + f.name] for f in fields(losses.LossWeights)
                                        if "lambda_" + f.name in given})
    except ValueError as e:
        p.error(str(e))
    return cfg, model_fields, weights, args


def main(argv=None):
    cfg, model_fields, weights, args = parse_args(argv)
    torch.set_num_threads(evaluate.free_cores())                         # a busy core is not ours to share
    if args["bench"]:
        bench(cfg, weights, model_fields, model.VARIANTS)
        return
    out = cfg.out or os.path.join("runs", cfg.variant)
    base_out = args.get("base", os.path.join(out, "base.pt")) if args["make_base"] else None
    try:                                                                 # refused before anything is written
        base = preflight(cfg, model_fields, out, base_out, args["resume"], args["overwrite"])
    except (OSError, ValueError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)                 # one line, exit 2 like a bad flag
        raise SystemExit(2) from e
    ckpt_path, _ = train(cfg, weights, model_fields, resume=args["resume"], base=base)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    model.write_policy(ckpt_path, os.path.join(os.path.dirname(ckpt_path), "policy.pt"))  # evaluation weights, to ship
    if base_out:
        command = "python train.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        sha = model.write_policy(ckpt_path, base_out, command=command)
        print(f"base: {base_out} ({os.path.getsize(base_out) / 2**20:.1f} MB), SHA-256 {sha}; fine-tune from it with "
              f"--base {base_out} --base-sha256 {sha}, or copy it to {BASE_PATH} and record it as train.BASE_SHA256 "
              "to ship it")
    evaluate.after_training(ckpt_path)


def preflight(cfg, model_fields, out, base_out, resume, overwrite):
    """What a run checks before it writes anything: its folder can be made; resuming, that its checkpoint opens; else
    that it replaces no run (or base) unless asked to (--overwrite), the base when fine-tuning, then it makes the
    folder. Raises OSError or ValueError with the one line to print; returns the base (None: from scratch, resuming)."""
    evaluate.check_out(out, make=False)
    ckpt = os.path.join(out, "ckpt.pt")
    if resume:
        model.load_checkpoint(ckpt)
        return None
    for path in [ckpt, os.path.join(out, "policy.pt"), *([base_out] if base_out else [])]:
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} already exists ({describe(path)}); continue that run with --resume, "
                                  f"write elsewhere with --out, or replace it with --overwrite")
    base = None if cfg.from_scratch else load_base(cfg.base, cfg.base_sha256)
    if base is not None:
        fine_tune_config(base, cfg.variant, model_fields)
    evaluate.check_out(out)                                              # made now, before the first step
    return base


def describe(path):
    """A checkpoint's run label and step, for a message."""
    try:
        return "{run}, step {step}".format(**model.load_checkpoint(path))
    except (OSError, ValueError, KeyError):
        return "not a checkpoint this code reads"


if __name__ == "__main__":
    main()
