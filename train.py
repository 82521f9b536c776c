"""Train a GaussianDream++ policy: `python train.py` does the whole job on 2 CPU cores.

1. collects expert demos into data/demos if they are missing (sim.collect),
2. trains the `full` variant: L = L_act + lambda_cur L_cur + lambda_fut L_fut (losses.py), rendering only a
   subset of the batch, the horizons and the views each step (the world terms stay exact, just subsampled),
3. checkpoints atomically to runs/<variant>/ckpt.pt (resume with --resume),
4. evaluates the deployed policy briefly and writes the decoded-world figure.

    python train.py --variant pi05 --steps 3000 --out runs/pi05
    python train.py --tiny                       # a few seconds: the smoke setting the tests use
"""
import argparse
import math
import os
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile, record_function

import losses
import model
import sim

CKPT_FORMAT = "gaussiandream-pp-teaching/1"
TINY_MODEL = {"d_model": 32, "d_expert": 16, "n_layers": 1, "n_heads": 2, "head_dim": 16}  # the --tiny setting's model


@dataclass
class TrainConfig:
    variant: str = "full"        # one of model.VARIANTS
    episodes: int = 200          # expert demos (seeds data_seed ..)
    data_seed: int = 0           # first demo seed; evaluation uses seeds from 1_000_000 on
    data_dir: str = "data/demos"  # demo cache (git-ignored)
    steps: int = 6000            # optimiser steps
    batch_size: int = 32
    lr: float = 1e-3             # AdamW peak learning rate, linear warmup then cosine decay to 10%
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0       # max gradient norm
    clip_head_apart: bool = True  # the World Representation Head's gradient is clipped apart from the policy's
    ema: float = 0.999           # decay of the weight EMA used for evaluation
    shift_pad: int = 4           # random-shift augmentation of the policy's images, pixels
    render_batch: int = 1        # samples of the batch whose worlds are decoded and rendered each step
    render_horizons: int = 1     # horizon slots rendered each step (drawn at random from the 4)
    render_views: int = 1        # camera views rendered each step (drawn at random; the world is shared by both)
    render_size: int = 32        # supervision images are rendered at this size (targets area-downsampled)
    seed: int = 0
    out: str = ""                # run folder; default runs/<variant>
    device: str = ""             # default: cuda when present, else cpu
    eval_episodes: int = 20      # closed-loop episodes after training (standard condition)
    ckpt_every: int = 250
    log_every: float = 5.0       # seconds between log lines


def tiny(cfg):
    """The smoke setting: seconds on a CPU, every code path exercised."""
    return TrainConfig(**{**asdict(cfg), "episodes": 2, "steps": 4, "batch_size": 4, "warmup": 1,
                          "render_batch": 2, "render_horizons": 2, "render_views": 1, "eval_episodes": 1,
                          "ckpt_every": 2, "log_every": 0.0})


class Demos:
    """All demo steps in memory, and the batches (policy inputs + world supervision targets) drawn from them."""

    def __init__(self, files, chunk, horizons, field_size):
        eps = sim.load_demos(files)
        if not eps:
            raise RuntimeError("no expert demos were collected: the expert failed every episode")
        self.arrays = {k: np.concatenate([e[k] for e in eps]) for k in eps[0] if k != "instruction"}
        self.instructions = sum(([e["instruction"]] * len(e["state"]) for e in eps), [])
        self.last = np.concatenate([np.full(len(e["state"]), len(e["state"]) - 1) for e in eps])  # per step
        starts = np.cumsum([0] + [len(e["state"]) for e in eps])[:-1]
        self.last += np.repeat(starts, [len(e["state"]) for e in eps])  # global index of the episode's last step
        self.chunk, self.horizons, self.field = chunk, np.array(horizons), field_size
        self.n = len(self.last)

    def stats(self):
        a, s = self.arrays["action"], self.arrays["state"]
        std = lambda x: np.maximum(x.std(0), 1e-3)                       # noqa: E731
        return [torch.tensor(v, dtype=torch.float32) for v in (s.mean(0), std(s), a.mean(0), std(a))]

    def policy_batch(self, idx, rng, pad, keep=0):
        """Policy inputs for steps idx; all but the first `keep` samples (those whose worlds are rendered against
        pixel-aligned targets) get the random-shift augmentation, with K shifted to match (the crop is a camera
        whose principal point moved), so the calibrated world-token embeddings stay true."""
        A = self.arrays
        steps = np.minimum(idx[:, None] + np.arange(self.chunk), self.last[idx][:, None])  # past the end: the
        rgb = torch.from_numpy(A["rgb"][idx]).permute(0, 1, 4, 2, 3).float() / 255  # resting frame's hold
        K = torch.from_numpy(A["K"][idx]).clone()                        # (B, V, 3, 3)
        if pad:
            rgb[keep:], offset = random_shift(rgb[keep:], pad, rng)      # offset (B-keep, V, 2) pixels
            K[keep:, :, :2, 2] -= offset
        return {"rgb": rgb, "state": torch.from_numpy(A["state"][idx]),
                "instruction": [self.instructions[i] for i in idx],
                "K": K, "viewmat": torch.from_numpy(A["viewmat"][idx]), "actions": torch.from_numpy(A["action"][steps])}

    def images(self, idx, views, size):
        """Targets of views (Vr,) at render size, flattened to M*Vr images: rgb (M*Vr,3,S,S), depth and valid
        (M*Vr,1,S,S), K scaled to S (M*Vr,3,3), viewmat (M*Vr,4,4)."""
        H = self.arrays["rgb"].shape[2]
        A = {k: self.arrays[k][idx][:, views] for k in ("rgb", "valid", "depth", "K", "viewmat")}  # (M, Vr, ...)
        f = H // size
        pool = lambda x: x.reshape(*x.shape[:-2], size, f, size, f)    # noqa: E731
        rgb = pool(torch.from_numpy(A["rgb"]).permute(0, 1, 4, 2, 3).float() / 255).mean((-3, -1))
        valid = pool(torch.from_numpy(A["valid"])).all(-1).all(-2)[:, :, None]
        depth = pool(torch.from_numpy(A["depth"])).mean((-3, -1))[:, :, None]  # mixed only where invalid
        K = torch.from_numpy(A["K"]).clone()
        K[..., :2, :] *= size / H                                        # pixel centres stay at (j+0.5, i+0.5)
        flat = lambda x: x.flatten(0, 1)                                 # noqa: E731  (M*Vr, ...)
        return {"rgb": flat(rgb), "depth": flat(depth), "valid": flat(valid), "K": flat(K),
                "viewmat": flat(torch.from_numpy(A["viewmat"]))}

    def world_targets(self, idx, rng, cfg, future):
        """Current targets for idx, and future targets for cfg.render_horizons random slots (eq:future_render),
        both seen from the same cfg.render_views random views."""
        A, s = self.arrays, self.arrays["rgb"].shape[2] // self.field
        views = np.sort(rng.choice(A["rgb"].shape[1], cfg.render_views, replace=False))
        targets = {"cur": {**self.images(idx, views, cfg.render_size), "index": torch.arange(len(idx))}}
        if not future:
            return targets
        slot = np.sort(rng.choice(len(self.horizons), cfg.render_horizons, replace=False))
        th = idx[:, None] + self.horizons[slot]                          # (R, Hr) global step of t+h
        ok = th <= self.last[idx][:, None]                               # inside the episode
        th = np.where(ok, th, idx[:, None])
        t = np.repeat(idx, len(slot))
        src = lambda x: x[t][:, :, s // 2::s, s // 2::s]                # noqa: E731  each Gaussian's pixel
        flow, static = sim.scene_flow(src(A["depth"]), A["K"][t], A["viewmat"][t], src(A["seg"]), src(A["valid"]),
                                      A["poses"][t][:, None], A["poses"][th.ravel()][:, None], stride=s)
        per_gauss = lambda x: torch.from_numpy(x.reshape(len(idx), len(slot), -1, *x.shape[4:]))  # noqa: E731
        targets["fut"] = {**self.images(th.ravel(), views, cfg.render_size), "index": torch.arange(len(idx)),
                          "slot": torch.from_numpy(slot), "horizon_valid": torch.from_numpy(ok),
                          "flow": per_gauss(flow), "flow_valid": per_gauss(src(A["valid"]) & (src(A["seg"]) >= 0)),
                          "static": per_gauss(static)}
        return targets


def train_step(policy, opt, demos, cfg, weights, rng, device, shard=None, batch_size=None):
    """One optimiser step on a random batch drawn from `shard` (demo step indices, default all); the head decodes
    and renders only the first render_batch samples. `policy` may be wrapped in DistributedDataParallel."""
    core = getattr(policy, "module", policy)                             # the Policy inside a DDP wrapper
    shard = np.arange(demos.n) if shard is None else shard
    idx = shard[rng.integers(0, len(shard), batch_size or cfg.batch_size)]
    keep = cfg.render_batch if core.cfg.has_head else 0
    with record_function("data"):
        batch = to_device(demos.policy_batch(idx, rng, cfg.shift_pad, keep), device)
        targets, world_index = {}, None
        if core.cfg.has_head:
            targets = to_device(demos.world_targets(idx[:cfg.render_batch], rng, cfg, core.cfg.has_future), device)
            world_index = torch.arange(cfg.render_batch, device=device)
    out = policy(batch, world_index=world_index)
    with record_function("losses"):
        loss, terms, _ = losses.total_loss(out, targets, weights)
    with record_function("backward"):
        opt.zero_grad(set_to_none=True)
        loss.backward()
    with record_function("optimizer"):
        clip_gradients(core, cfg.grad_clip, cfg.clip_head_apart)
        opt.step()
    return loss.detach(), terms


def clip_gradients(policy, max_norm, head_apart=True):
    """Clip the policy's and the training-only head's gradient norms each on its own (head_apart), or both as one.
    One global norm lets the head's motion terms (L1, whose gradient does not shrink near the optimum) scale down
    the policy's step: a trained `coupled with L_stat` head's gradient norm was ~25x the policy's. The head's
    gradient into the backbone counts with the policy either way."""
    head = list(policy.head.parameters()) if policy.head is not None and head_apart else []
    ids = {id(p) for p in head}
    for group in ([p for p in policy.parameters() if id(p) not in ids], head):
        if group:
            torch.nn.utils.clip_grad_norm_(group, max_norm)


def bench_setup(cfg, variants):
    """Up to 40 cached demos and, per variant, a fresh policy with its optimiser (for --bench and --profile)."""
    files = sim.collect(min(cfg.episodes, 40), seed=cfg.data_seed, out_dir=cfg.data_dir, verbose=False)
    vocab = model.Tokenizer.build([str(np.load(f)["instruction"]) for f in files])
    cfgs = {v: model.ModelConfig(variant=v, vocab=vocab) for v in variants}
    demos = Demos(files, cfgs[variants[0]].chunk, cfgs[variants[0]].horizons, cfgs[variants[0]].field_size)
    runs = {}
    for v, mcfg in cfgs.items():
        policy = model.Policy(mcfg)
        policy.set_normalization(*demos.stats())
        runs[v] = (policy, torch.optim.AdamW(policy.parameters(), lr=cfg.lr))
    return demos, runs


def bench(cfg, variants, steps=20):
    """Median training-step time of each variant at the same batch size, interleaved in one run."""
    demos, runs = bench_setup(cfg, variants)
    rng, times = np.random.default_rng(0), {v: [] for v in variants}
    for i in range(steps + 2):                                           # 2 warm-up rounds
        for v in variants:
            t0 = time.perf_counter()
            train_step(*runs[v], demos, cfg, losses.LossWeights(), rng, torch.device("cpu"))
            if i >= 2:
                times[v].append(time.perf_counter() - t0)
    base = np.median(times[variants[0]])
    print(f"| variant | ms / training step (batch {cfg.batch_size}, median of {steps}) | ratio to {variants[0]} |")
    print("|---|---|---|")
    for v in variants:
        print(f"| {v} | {np.median(times[v]) * 1e3:.0f} | {np.median(times[v]) / base:.2f} |")


def profile_step(cfg, variant="full", steps=5):
    """Where one training step's time goes: torch.profiler over `steps` steps (after 2 warm-up steps), summed
    by the labels train_step, Policy.forward and losses.render put on each part."""
    demos, runs = bench_setup(cfg, [variant])
    (policy, opt), rng = runs[variant], np.random.default_rng(0)
    run = lambda: train_step(policy, opt, demos, cfg, losses.LossWeights(), rng, torch.device("cpu"))  # noqa: E731
    run(), run()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            run()
        total = (time.perf_counter() - t0) / steps * 1e3
    ms = {e.key: e.cpu_time_total / 1e3 / steps for e in prof.key_averages()}
    parts = ["data", "backbone", "expert", "head", "rasterizer", "losses", "backward", "optimizer"]
    print(f"| {variant} step, batch {cfg.batch_size} | ms | share of the {total:.0f} ms step |\n|---|---|---|")
    for k in parts:  # rasterizer (forward) is inside losses; its backward is inside backward
        print(f"| {k} | {ms.get(k, 0):.0f} | {ms.get(k, 0) / total:.0%} |")
    back = ms.get("_RenderTilesBackward", 0.0)                          # the hand-written backward
    print(f"| rasterizer backward (inside backward) | {back:.0f} | {back / total:.0%} |")


def random_shift(rgb, pad, rng):
    """DrQ-style augmentation: replicate-pad each image by `pad` pixels and crop back at a random offset.
    Returns the images and the offset (B,V,2) by which scene content moved in x and y (pixels)."""
    B, V, C, H, W = rgb.shape
    if B == 0:                                                           # every sample is rendered: none to shift
        return rgb, torch.zeros(0, V, 2)
    padded = F.pad(rgb.flatten(0, 1), (pad,) * 4, mode="replicate")     # (B*V, C, H+2p, W+2p)
    dx, dy = rng.integers(0, 2 * pad + 1, (2, B * V))
    crops = [padded[i, :, y:y + H, x:x + W] for i, (x, y) in enumerate(zip(dx, dy))]
    offset = torch.from_numpy(np.stack([dx, dy], -1) - pad).float().reshape(B, V, 2)
    return torch.stack(crops).reshape(B, V, C, H, W), offset


def to_device(obj, device):
    if torch.is_tensor(obj):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: to_device(v, device) for k, v in obj.items()}
    return obj


def save_checkpoint(path, **ckpt):
    """Write to a temp file, then rename: an interrupted run keeps the last complete checkpoint."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    torch.save({"format": CKPT_FORMAT, **ckpt}, tmp)
    os.replace(tmp, path)


def train_config_of(ckpt):
    """The TrainConfig a checkpoint was trained with. Fields that older checkpoints lack get the value those runs
    used: every view rendered each step, one global gradient norm."""
    old = {"render_views": ckpt["model_config"]["n_views"], "clip_head_apart": False}
    return TrainConfig(**{**old, **ckpt["train_config"]})


def kept_static_consistency(ckpt):
    """A `coupled` checkpoint of the earlier definition, which trained with L_stat; `coupled` records it as 0."""
    return ckpt["model_config"]["variant"] == "coupled" and bool(ckpt["loss_weights"].get("stat", 0))


def load_checkpoint(path, map_location="cpu"):
    """The checkpoint dict, or a clear error for a missing, corrupt or foreign file."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path}; create it with: python train.py --out "
                                f"{os.path.dirname(path) or '.'}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:
        raise ValueError(f"checkpoint {path} is corrupt or not a torch file ({type(e).__name__}); recreate it "
                         f"with: python train.py --out {os.path.dirname(path) or '.'}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {path} has format {found!r}, this code reads {CKPT_FORMAT!r}; retrain "
                         f"with: python train.py --out {os.path.dirname(path) or '.'}")
    return ckpt


def build_policy(ckpt, weights="ema"):
    """Rebuild the policy a checkpoint describes (its config, vocabulary and normalisation included)."""
    try:
        policy = model.Policy(model.ModelConfig(**ckpt["model_config"]))
        policy.load_state_dict(ckpt[weights])
    except (KeyError, TypeError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"checkpoint does not match this code's model: {first}") from e
    return policy


def lr_at(step, cfg):
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def train_config(args):
    return TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig) if hasattr(args, f.name)},
                       clip_head_apart=not args.global_clip)


def loss_weights(args):
    w = losses.LossWeights()
    for term in ("rgb", "depth", "alpha", "flow"):
        if getattr(args, f"no_{term}"):
            setattr(w, term, 0.0)
    return w


def distributed(device):
    """Under torchrun (RANK, WORLD_SIZE, LOCAL_RANK in the environment) join the process group, as nanoGPT does:
    gloo on CPU, nccl on CUDA, one GPU per local rank. Returns (rank, world size, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs; use "
                               f"--nproc_per_node <= {torch.cuda.device_count()} or --device cpu")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=world)
    return rank, world, device


def train(cfg, weights, resume=False, model_overrides=None):
    """Train one policy; returns (checkpoint path, trained policy). resume: continue <out>/ckpt.pt as it was
    configured (its settings and loss weights; only steps and device come from cfg). Under torchrun every rank
    trains on its own shard with batch_size / world_size samples; only rank 0 logs and checkpoints."""
    ckpt_path = os.path.join(cfg.out or os.path.join("runs", cfg.variant), "ckpt.pt")
    prior = load_checkpoint(ckpt_path) if resume else None
    if prior is not None:
        cfg = replace(train_config_of(prior), steps=cfg.steps, device=cfg.device)
        weights = losses.LossWeights(**prior["loss_weights"])
        if kept_static_consistency(prior):
            raise ValueError(f"{ckpt_path} is a `coupled` run of the earlier definition, which kept L_stat; this "
                             f"code's `coupled` has no static consistency. Retrain: python train.py --variant coupled")
    rank, world, device = distributed(torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")))
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} must be divisible by the {world} processes")
    if cfg.render_batch > cfg.batch_size // world:
        raise ValueError(f"render_batch {cfg.render_batch} exceeds the per-process batch {cfg.batch_size // world}")
    torch.manual_seed(cfg.seed + 100_003 * rank)                         # ranks draw different flow noise
    rng = np.random.default_rng(cfg.seed if world == 1 else [cfg.seed, rank])  # and different batches
    if rank == 0:                                                        # one writer for the demo cache
        files = sim.collect(cfg.episodes, seed=cfg.data_seed, out_dir=cfg.data_dir)
    if world > 1:
        dist.barrier()
    if rank > 0:
        files = sim.collect(cfg.episodes, seed=cfg.data_seed, out_dir=cfg.data_dir, verbose=False)
    if prior is not None:
        mcfg = model.ModelConfig(**prior["model_config"])
    else:
        vocab = model.Tokenizer.build([str(np.load(f)["instruction"]) for f in files])
        mcfg = model.ModelConfig(**{"variant": cfg.variant, "vocab": vocab, **(model_overrides or {})})
    if mcfg.variant == "coupled":                                        # no static consistency: the checkpoint
        weights = replace(weights, stat=0.0)                             # records L_stat as off
    if not 1 <= cfg.render_views <= mcfg.n_views:
        raise ValueError(f"render_views {cfg.render_views} must be between 1 and the {mcfg.n_views} views")
    demos = Demos(files, mcfg.chunk, mcfg.horizons, mcfg.field_size)
    shard = np.arange(rank, demos.n, world)                              # this rank's demo steps
    policy = model.Policy(mcfg)
    policy.set_normalization(*demos.stats())
    policy.to(device).train()                                            # before the optimiser holds its state
    ema = model.Policy(mcfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    if prior is not None:
        policy.load_state_dict(prior["model"])
        opt.load_state_dict(prior["optimizer"])
        step = prior["step"]
        if world == 1:                                                   # the same batches as an unbroken run
            rng.bit_generator.state = prior["rng"]["numpy"]
            torch.set_rng_state(prior["rng"]["torch"])
            if device.type == "cuda" and prior["rng"]["cuda"] is not None:
                torch.cuda.set_rng_state_all(prior["rng"]["cuda"])
        else:  # only rank 0's streams were saved: each rank starts a fresh one, not a replay of step 0's batches
            rng = np.random.default_rng([cfg.seed, rank, step])
            torch.manual_seed(int(rng.integers(2 ** 62)))
        print(f"resumed {ckpt_path} at step {step}")
    net = policy                                                         # what train_step calls
    if world > 1:
        # DDP broadcasts rank 0's weights, then averages gradients every step. Unused parameters are allowed: a
        # switched-off term, or a step whose sampled horizons all fall past the episode's end, leaves part of the
        # head without a gradient. A rank that stops (a non-finite loss) makes torchrun stop the others.
        net = torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=True)
    ema.load_state_dict(prior["ema"] if prior is not None else policy.state_dict())  # after the broadcast
    ema.to(device).eval().requires_grad_(False)

    saved = {"step": prior["step"] if prior is not None else None}

    def checkpoint():
        saved["step"] = step
        save_checkpoint(ckpt_path, model_config=asdict(mcfg), train_config=asdict(cfg), loss_weights=asdict(weights),
                        model=policy.state_dict(), ema=ema.state_dict(), optimizer=opt.state_dict(), step=step,
                        rng={"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
                             "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else None})

    log = print if rank == 0 else (lambda *a, **k: None)
    log(f"training {cfg.variant} on {device} x {world}: {demos.n} samples from {len(files)} demos, "
        f"{policy.param_counts()['total'] / 1e6:.2f}M parameters, {cfg.steps} steps")
    t_log, t_start, start_step = time.time(), time.time(), step
    while step < cfg.steps:
        t0 = time.time()
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        try:
            loss, terms = train_step(net, opt, demos, cfg, weights, rng, device, shard, cfg.batch_size // world)
        except FloatingPointError as e:
            last = f"{ckpt_path} (step {saved['step']})" if saved["step"] is not None else "none yet"
            raise SystemExit(f"training stopped at step {step + 1}: {e}. Last good checkpoint: {last}") from e
        with torch.no_grad():
            for e, p in zip(ema.state_dict().values(), policy.state_dict().values()):
                e.copy_(e * cfg.ema + p * (1 - cfg.ema) if e.is_floating_point() else p)
        step += 1
        if rank == 0 and (step % cfg.ckpt_every == 0 or step == cfg.steps):
            checkpoint()
        if time.time() - t_log >= cfg.log_every or step == cfg.steps:
            ms = (time.time() - t0) * 1e3
            eta = (time.time() - t_start) / (step - start_step) * (cfg.steps - step)
            log(f"step {step:5d} | loss {loss.item():.4f} | " + " ".join(f"{k} {v:.4f}" for k, v in terms.items())
                  + f" | {ms:.0f} ms/step | eta {eta / 60:.1f} min", flush=True)
            t_log = time.time()
    if world > 1:
        dist.barrier()                                                   # rank 0's checkpoint is complete
        dist.destroy_process_group()
    return ckpt_path, policy


def world_figure(ckpt, path, t_frac=0.4):
    """The paper's qualitative figure: ground truth, Current Reconstruction and Future Prediction, RGB and depth,
    both views, for one demo step; written as a PNG. Needs a checkpoint whose policy has the head."""
    import cv2
    cfg, policy = train_config_of(ckpt), build_policy(ckpt).eval()
    if not policy.cfg.has_head:
        raise ValueError(f"variant {policy.cfg.variant!r} has no World Representation Head to visualise")
    files = sim.collect(1, seed=cfg.data_seed, out_dir=cfg.data_dir, verbose=False)
    demos = Demos(files, policy.cfg.chunk, policy.cfg.horizons, policy.cfg.field_size)
    size, idx = demos.arrays["rgb"].shape[2], np.array([int(t_frac * demos.n)])
    rng = np.random.default_rng(0)
    fig_cfg = TrainConfig(**{**asdict(cfg), "render_size": size, "render_horizons": len(policy.cfg.horizons),
                                         "render_views": policy.cfg.n_views})
    targets = demos.world_targets(idx, rng, fig_cfg, policy.cfg.has_future)
    with torch.no_grad():
        world = policy(demos.policy_batch(idx, rng, 0))["world"]
        V = policy.cfg.n_views
        cur = losses.render(losses.repeat_views(world, V), targets["cur"]["K"], targets["cur"]["viewmat"], size)
    columns = [("ground truth t", targets["cur"]["rgb"], targets["cur"]["depth"], targets["cur"]["valid"]),
               ("current recon.", cur[0], cur[1], cur[2] > 0.5)]
    if policy.cfg.has_future:
        slot = int(np.flatnonzero(targets["fut"]["horizon_valid"][0].numpy())[-1])  # the longest valid horizon
        fut = {k: v[:, slot] for k, v in world["future"].items() if v is not None}
        tf = {k: targets["fut"][k].reshape(len(policy.cfg.horizons), -1, *targets["fut"][k].shape[1:])[slot]
              for k in ("rgb", "depth", "valid", "K", "viewmat")}
        with torch.no_grad():
            pred = losses.render(losses.repeat_views(fut, V), tf["K"], tf["viewmat"], size)
        h = policy.cfg.horizons[slot]
        columns += [(f"ground truth t+{h}", tf["rgb"], tf["depth"], tf["valid"]),
                    (f"future pred. t+{h}", pred[0], pred[1], pred[2] > 0.5)]
    lo, hi = float(targets["cur"]["depth"][targets["cur"]["valid"]].min()), float(
        targets["cur"]["depth"][targets["cur"]["valid"]].max())
    tiles = []
    for name, rgb, depth, valid in columns:
        rows = []
        for v in range(rgb.shape[0]):
            img = (rgb[v].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)[..., ::-1]
            d = ((depth[v, 0].numpy() - lo) / max(hi - lo, 1e-6)).clip(0, 1)
            dimg = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
            dimg[~valid[v, 0].numpy()] = 0
            rows += [img, dimg]
        col = cv2.resize(np.concatenate(rows, 0), None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
        label = np.full((24, col.shape[1], 3), 255, np.uint8)
        cv2.putText(label, name, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        tiles.append(np.concatenate([label, col], 0))
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    cv2.imwrite(path, np.concatenate(tiles, 1))
    return path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="Train a GaussianDream++ (teaching scale) policy.")
    p.add_argument("--variant", default="full", choices=model.VARIANTS, help="model variant / ablation row")
    for term in ("rgb", "depth", "alpha", "flow"):
        p.add_argument(f"--no-{term}", action="store_true", help=f"switch the {term} supervision off")
    defaults = TrainConfig()
    for name, help_ in (("steps", "optimiser steps"), ("episodes", "expert demos"), ("batch_size", "batch size"),
                        ("seed", "training seed"), ("eval_episodes", "closed-loop episodes after training (0: none)"),
                        ("render_views", "camera views rendered per step (1 or 2)")):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(defaults, name), help=help_)
    p.add_argument("--global-clip", action="store_true", help="clip the head's and the policy's gradients as one")
    p.add_argument("--out", default="", help="run folder (default runs/<variant>)")
    p.add_argument("--data-dir", default=defaults.data_dir, help="demo cache folder")
    p.add_argument("--device", default="", help="cpu or cuda (default: cuda when present)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/ckpt.pt")
    p.add_argument("--tiny", action="store_true", help="seconds-long smoke run (tests)")
    p.add_argument("--bench", action="store_true", help="time a training step of every variant and stop")
    p.add_argument("--profile", action="store_true", help="where one training step's time goes, and stop")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(min(torch.get_num_threads(), os.cpu_count() or 1))
    cfg = train_config(args)
    if args.bench:
        bench(cfg, model.VARIANTS)
        return
    if args.profile:
        profile_step(cfg, args.variant)
        return
    overrides = None
    if args.tiny:
        cfg = tiny(cfg)
        overrides = TINY_MODEL
    ckpt_path, _ = train(cfg, loss_weights(args), resume=args.resume, model_overrides=overrides)
    if int(os.environ.get("RANK", "0")) == 0:
        import evaluate
        evaluate.after_training(ckpt_path, cfg.eval_episodes)


if __name__ == "__main__":
    main()
