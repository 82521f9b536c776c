"""Closed-loop evaluation of a trained policy under the LIBERO-Plus style shifts, and what a reader looks at.

    python evaluate.py --shift layout            # 50 episodes over levels 1-5, success with a 95% Wilson interval
    python evaluate.py --shift all               # standard + the seven shifts, a table like the paper's
    python evaluate.py --shift all --expert      # the scripted expert in the policy's place
    python evaluate.py --visualize               # decoded-world figure and its errors (variants with a head)
    python evaluate.py --probe                   # how far camera, light, background move features and actions
    python evaluate.py --latency                 # one action chunk, deployed policy vs a pi05 policy
    python evaluate.py --compare <report.json>.. # the main table from reports, paired by training seed

The policy is deployed first (policy.deploy(): no World Representation Head, no renderer). It predicts an
action chunk of H_a steps and executes the first --exec-steps of them before predicting again (receding
horizon). A shift's score pools its levels 1-5, as LIBERO-Plus scores a dimension: episode i runs at level
1 + i % 5 with seed --seed + i. The episodes of a condition are stepped together, one batched policy call for
all live episodes; each draws its flow noise from its own generator, so batching changes no episode's draws.
Test seeds start at 1,000,000 (final tables), validation seeds at 2,000,000 (every recipe and calibration).
Everything is written under --out (default runs/<the checkpoint's folder name>/<what>).
"""
import argparse
import json
import math
import os
import re
import sys
import time

import numpy as np
import torch

import losses
import model
import sim
import splat


EVAL_SEED = 1_000_000  # test seeds, for final tables; every recipe and calibration choice uses VAL_SEED
VAL_SEED = 2_000_000
LEVELS = (1, 2, 3, 4, 5)
DEFAULT_CKPT = "runs/full/ckpt.pt"  # python train.py writes it
SHIPPED_CKPT = "results/main/full_s0/policy.pt"  # what the default evaluates right after cloning
COLOURS = [(200, 120, 40), (40, 110, 230), (60, 170, 60), (150, 60, 170), (40, 40, 200), (120, 120, 120),
           (30, 180, 200), (140, 90, 20), (160, 160, 0), (40, 70, 140), (190, 100, 220), (0, 0, 0)]  # charts, BGR
EXEC_STEPS = 2  # actions run per chunk: on validation seeds (benchmark v1) as good as 1, within the noise, at half
# the policy calls; longer open-loop runs did worse


# ---------------------------------------- part 1: running a policy (conditions, sweep, world figure, probes, latency)
def wilson(successes, n, z=1.96):
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def obs_to_batch(obs, device):
    """Env observations (a list) -> the policy's batch (images float in [0,1], (B,V,3,H,W)). K and viewmat are the
    cameras as they are, a shifted agentview's too: the world tokens read the true calibration (pi05 reads none)."""
    x = {k: torch.from_numpy(np.stack([o[k] for o in obs])).to(device) for k in ("rgb", "state", "K", "viewmat")}
    return {"rgb": x["rgb"].permute(0, 1, 4, 2, 3).float().div(255), "state": x["state"],
            "instruction": [o["instruction"] for o in obs], "K": x["K"], "viewmat": x["viewmat"]}


class Episode:
    """One live episode: its seed, shift strength (0: standard), flow-noise generator, last observation and frames."""

    def __init__(self, env, index, seed, shift, strength, record):
        self.env, self.index, self.seed, self.strength = env, index, seed, strength
        self.obs, self.info = env.reset(seed=seed, options={"shift": shift, "strength": strength or 1})
        self.task = self.info["task"]
        self.noise = torch.Generator().manual_seed(seed)
        self.frames = [] if record else None

    def step(self, action, observe):
        obs, _, terminated, truncated, self.info = self.env.step(action, observe or self.frames is not None)
        self.obs = obs if obs is not None else self.obs
        if self.frames is not None:
            self.frames.append(np.concatenate(list(obs["rgb"]), 1))
        self.steps, self.final_state = self.env.steps, self.env.state()  # the env may run another episode next
        return terminated or truncated


def run_condition(envs, policy, shift, episodes, seed, strengths, exec_steps, videos=0, progress=None):
    """Every episode of one condition, len(envs) at a time, one batched policy call per chunk (policy None: the
    expert, one action a call); episode i: seed seed + i, strength strengths[i % len(strengths)]. In order."""
    queue, live, done = list(range(episodes)), [], []
    device = next(policy.parameters()).device if policy is not None else "cpu"
    while queue or live:
        free = [e for e in envs if all(ep.env is not e for ep in live)]
        while queue and free:
            i = queue.pop(0)
            live.append(Episode(free.pop(), i, seed + i, shift, strengths[i % len(strengths)], i < videos))
        if policy is None:
            chunks = [[ep.env.expert_action()] for ep in live]
        else:
            noise = torch.stack([torch.randn(policy.cfg.chunk, policy.cfg.action_dim, generator=e.noise) for e in live])
            chunks = policy.sample_actions(obs_to_batch([ep.obs for ep in live], device), noise.to(device))
            chunks = chunks.cpu().numpy()[:, :exec_steps]                # (B, exec_steps, 4)
        for ep, chunk in zip(list(live), chunks):                        # only the chunk's last obs is read
            if any(ep.step(a, observe=policy is not None and j == len(chunk) - 1) for j, a in enumerate(chunk)):
                live.remove(ep)
                done.append(ep)
                if progress:
                    progress(done)
    return sorted(done, key=lambda ep: ep.index)


def evaluate(policy, shifts, episodes, seed, levels, exec_steps, out_dir, videos=3, batch=50, progress=True,
             meta=None, tasks=1):
    """Run `episodes` episodes per shift over `levels` (integer strengths), `batch` at a time, in a scene of `tasks`
    tasks (as the policy was trained; policy None: the expert); returns the report (also written, with videos)."""
    conditions = [(shift, [0] if shift == "standard" else list(levels)) for shift in shifts]
    records = run_conditions(policy, conditions, episodes, seed, exec_steps, out_dir, videos, batch, progress, tasks)
    return write_json(os.path.join(out_dir, "report.json"), {**(meta or {}), "episodes": records, "rates": rates(
        records, shifts), "levels": list(levels), "exec_steps": exec_steps, "tasks": tasks})


def sweep(policy, shift, strengths, episodes, seed, exec_steps, out_dir, videos=0, batch=50, meta=None, tasks=1):
    """The robustness curve: `episodes` episodes at each strength of `shift` (0: standard), the same seeds at every
    strength. Returns the report (also written as JSON): every episode with its strength, "rates" per strength."""
    conditions = [("standard" if s == 0 else shift, [s]) for s in strengths]
    records = run_conditions(policy, conditions, episodes, seed, exec_steps, out_dir, videos, batch, True, tasks)
    by = {f"{s:g}": summary([r for r in records if r["strength"] == s]) for s in strengths}
    return write_json(os.path.join(out_dir, "report.json"), {**(meta or {}), "sweep": shift, "strengths": list(
        strengths), "episodes": records, "rates": by, "exec_steps": exec_steps, "tasks": tasks})


def run_conditions(policy, conditions, episodes, seed, exec_steps, out_dir, videos, batch, progress, tasks):
    """[(shift, strengths)] -> the records of `episodes` episodes each (run_condition), videos written under
    out_dir. The progress counter rewrites one line on a terminal and prints a whole line per condition elsewhere."""
    os.makedirs(out_dir, exist_ok=True)
    size = policy.cfg.image_size if policy is not None else 64
    envs = [sim.PickPlaceEnv(image_size=size, tasks=tasks) for _ in range(max(1, min(batch, episodes)))]
    records, tty = [], sys.stdout.isatty()
    for shift, strengths in conditions:
        name = shift if len(strengths) > 1 or shift == "standard" else f"{shift} {strengths[0]:g}"

        def show(done):                                                  # the terminal's counter line, rewritten
            print("\r" + counter(name, done, episodes), end="", flush=True)
        done = run_condition(envs, policy, shift, episodes, seed, strengths, exec_steps, videos,
                             show if progress and tty else None)
        for ep in done:
            records.append({"seed": ep.seed, "shift": shift, "strength": ep.strength, "task": list(ep.task),
                            "success": bool(ep.info["success"]), "outcome": ep.info["outcome"], "steps": ep.steps})
            if ep.frames:                                                # e.g. camera1.5_1000000.mp4
                write_video(os.path.join(out_dir, f"{name.replace(' ', '')}_{ep.seed}.mp4"), ep.frames,
                            ep.info["success"])
        if progress:
            print("" if tty else counter(name, done, episodes), flush=True)
    for env in envs:
        env.renderer.close()
    return records


def counter(name, done, episodes):
    """The progress of a condition: its episodes done (Episodes) and their successes."""
    return f"{name}: {len(done)}/{episodes} episodes, {sum(e.info['success'] for e in done)} successes"


def rates(records, shifts):
    """Success per shift (pooled over levels, and per level) with its Wilson interval and outcome counts; Overall
    pools the seven shifts, not standard, as LIBERO-Plus does."""
    out, pooled = {}, [s for s in shifts if s != "standard"] or shifts
    for shift in [*shifts, "overall"]:
        mine = [r for r in records if r["shift"] in (pooled if shift == "overall" else [shift])]
        by_level = {}
        for r in mine:
            by_level.setdefault(f"{r['strength']:g}" if r["shift"] != "standard" else "None", []).append(r["success"])
        out[shift] = {**summary(mine), "levels": {k: float(np.mean(v)) for k, v in sorted(by_level.items())}}
    return out


def summary(records):
    """Success of some episode records with its Wilson interval, their count and outcome counts."""
    wins = [r["success"] for r in records]
    return {"success": float(np.mean(wins)), "ci95": list(wilson(sum(wins), len(wins))), "episodes": len(wins),
            "outcomes": {o: sum(r["outcome"] == o for r in records) for o in sim.OUTCOMES}}


def world_figure(policy, out_dir, seed=VAL_SEED, t=20):
    """The paper's qualitative figure (policy with a head): ground truth, Current Reconstruction and Future Prediction,
    RGB and depth, both views, at step t of an expert episode of a validation seed, as out_dir/world.png, the
    frame's decoded Gaussians beside it as .ply (export_world). Returns the PNG's path."""
    if policy.head is None:
        raise ValueError(f"variant {policy.cfg.variant!r} has no World Representation Head to visualise")
    cfg, env = policy.cfg, sim.PickPlaceEnv(image_size=policy.cfg.image_size)
    frames = [env.reset(seed=seed)[0]]
    while len(frames) <= t + max(cfg.horizons):
        frames.append(env.step(env.expert_action())[0])
    batch = obs_to_batch([frames[t]], "cpu")
    policy = policy.eval()
    with torch.no_grad():
        gaussians = policy.decode_world(policy.encode(batch), batch, torch.arange(1))
        columns = [("ground truth t", frames[t]), ("current recon.", losses.render(
            losses.per_view(gaussians, cfg.n_views), seen_from(frames[t])))]
        if cfg.has_future:
            slot, h = len(cfg.horizons) - 1, cfg.horizons[-1]
            future = {k: gaussians["future"][k][:, slot] for k in losses.GAUSS}
            columns += [(f"ground truth t+{h}", frames[t + h]), (f"future pred. t+{h}", losses.render(
                losses.per_view(future, cfg.n_views), seen_from(frames[t + h])))]
    os.makedirs(out_dir, exist_ok=True)
    export_world(gaussians, cfg, batch["viewmat"][0, 0], out_dir)
    path = os.path.join(out_dir, "world.png")
    gt = frames[t]["depth"][frames[t]["valid"]]                         # the depth colours' range
    write_png(path, np.concatenate([figure_column(n, im, float(gt.min()), float(gt.max())) for n, im in columns], 1))
    return path


def seen_from(obs):
    """Cameras and images (for the size) as losses.render takes them: obs "rgb" (V,H,W,3) uint8, "K", "viewmat"."""
    return {"rgb": torch.from_numpy(obs["rgb"]).permute(0, 3, 1, 2).float() / 255, "K": torch.from_numpy(obs["K"]),
            "viewmat": torch.from_numpy(obs["viewmat"])}


def figure_column(name, im, lo, hi):
    """One labelled column of the figure per view, RGB over depth (viridis from lo to hi metres, black where
    invalid); im: an observation (the ground truth) or a render (rgb, depth, alpha)."""
    import cv2
    if isinstance(im, dict):
        rgb, depth, valid = im["rgb"], im["depth"], im["valid"]
    else:
        rgb = (im[0].permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255).astype(np.uint8)
        depth, valid = im[1][:, 0].numpy(), im[2][:, 0].numpy() > 0.5
    rows = []
    for v in range(len(rgb)):
        d = ((depth[v] - lo) / max(hi - lo, 1e-6)).clip(0, 1)
        dimg = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        dimg[~valid[v]] = 0
        rows += [np.ascontiguousarray(rgb[v][..., ::-1]), dimg]
    col = cv2.resize(np.concatenate(rows, 0), None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    label = np.full((24, col.shape[1], 3), 255, np.uint8)
    cv2.putText(label, name, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    return np.concatenate([label, col], 0)


def export_world(gaussians, cfg, viewmat, out_dir):
    """The decoded worlds of one frame as INRIA .ply files (splat.write_ply), world_current.ply and world_t+<h>.ply
    per horizon h, colours the degree-1 SH seen from the figure's camera (viewmat (4,4)). Returns the paths."""
    worlds = [("current", {k: gaussians[k][0] for k in losses.GAUSS})]
    if cfg.has_future:
        worlds += [(f"t+{h}", {k: gaussians["future"][k][0, s] for k in losses.GAUSS})
                   for s, h in enumerate(cfg.horizons)]
    paths, eye = [], splat.camera_centers(viewmat[None])
    for name, g in worlds:
        colors = splat.sh_to_color(g["sh"][None], g["means"][None], eye)[0]  # (N, 3)
        paths.append(os.path.join(out_dir, f"world_{name}.ply"))
        splat.write_ply(paths[-1], g["means"], g["quats"], g["scales"], g["opacities"], colors)
    return paths


def world_metrics(policy, episodes=4, seed=VAL_SEED, every=4, shift="standard", strength=1, data_dir=None):
    """The decoded world measured on held-out frames: every `every`-th step of expert episodes of validation seeds
    (fixed camera, or seen under `shift` at `strength`; cached in data_dir, default data/world_val[_<shift><s>]).
    Each render, full size, both views, against the simulator's image: PSNR (dB) and depth L1 (cm) on object pixels
    (gripper, cube, plates) and table pixels (the world body: table, floor); for residual futures the end-point
    error (cm) of m * delta_mu against the exact 3D flow on moving Gaussians, beside no motion's. Rows of a table."""
    cfg = policy.cfg
    if policy.head is None:
        raise ValueError(f"variant {cfg.variant!r} has no World Representation Head to measure")
    data_dir = data_dir or "data/world_val" + ("" if shift == "standard" else f"_{shift}{strength:g}")
    eps = sim.load_demos(sim.collect(episodes, seed=seed, out_dir=data_dir, image_size=cfg.image_size,
                                     camera_jitter=False, verbose=False, shift=shift, strength=strength))
    s, sums = cfg.image_size // cfg.field_size, {("current", "mse object"): [0.0, 0]}  # current first
    policy = policy.eval()
    for ep in eps:
        T, ts = len(ep["state"]), np.arange(0, len(ep["state"]), every)
        batch = obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                               "instruction": ep["instruction"]} for t in ts], "cpu")
        with torch.no_grad():
            gaussians = policy.decode_world(policy.encode(batch), batch, torch.arange(len(ts)))
        renders = [("current", gaussians, ts)]
        for slot, h in enumerate(cfg.horizons if cfg.has_future else ()):
            ok = ts + h < T
            renders.append((f"future t+{h}", {k: gaussians["future"][k][ok, slot] for k in losses.GAUSS}, ts[ok] + h))
            if gaussians["future"]["motion"] is not None:                    # residual futures: flow per Gaussian
                flow, static, supervised = losses.gaussian_flow(ep, ts[ok], ts[ok] + h, s)
                moving = (supervised & ~static).reshape(len(flow), -1)
                flow = flow.reshape(len(flow), -1, 3)                    # (n, N, 3) in the Gaussians' order
                motion = gaussians["future"]["motion"][ok, slot]
                _accumulate(sums, (f"future t+{h}", "flow"), (motion - flow).norm(dim=-1) * 100, moving)
                _accumulate(sums, (f"future t+{h}", "no motion"), flow.norm(dim=-1) * 100, moving)
        for name, gauss, at in [r for r in renders if len(r[2])]:       # some step t + h inside the episode
            tgt = seen_from({k: ep[k][at].reshape(-1, *ep[k].shape[2:]) for k in ("rgb", "K", "viewmat")})
            with torch.no_grad():
                rgb, depth, _ = losses.render(losses.per_view(gauss, cfg.n_views), tgt)
            seg = torch.from_numpy(ep["seg"][at]).flatten(0, 1)[:, None]  # (n*V, 1, H, W)
            valid = torch.from_numpy(ep["valid"][at]).flatten(0, 1)[:, None]
            err = ((rgb - tgt["rgb"]) ** 2).mean(1, keepdim=True)
            derr = (depth - torch.from_numpy(ep["depth"][at]).flatten(0, 1)[:, None]).abs() * 100
            for region, mask in (("object", valid & (seg > 0)), ("table", valid & (seg == 0))):
                _accumulate(sums, (name, "mse " + region), err, mask)
                _accumulate(sums, (name, "depth " + region), derr, mask)
    rows = []
    for name in dict.fromkeys(k[0] for k in sums):
        row = {"render": name}
        for region in ("object", "table"):
            row[f"PSNR {region} (dB)"] = -10 * math.log10(max(_mean(sums, (name, "mse " + region)), 1e-10))
            row[f"depth L1 {region} (cm)"] = _mean(sums, (name, "depth " + region))
        if (name, "flow") in sums:
            row["flow EPE (cm)"] = _mean(sums, (name, "flow"))
            row["no-motion EPE (cm)"] = _mean(sums, (name, "no motion"))
        rows.append(row)
    return rows


def _accumulate(sums, key, x, mask):
    """sums[key] += [sum of x over mask, pixels in mask]."""
    entry = sums.setdefault(key, [0.0, 0])
    entry[0] += float((x * mask).sum())
    entry[1] += int(mask.expand_as(x).sum())


def _mean(sums, key):
    """The mean that _accumulate gathered under key (0 over no pixels)."""
    return sums[key][0] / max(sums[key][1], 1)


def feature_change(policy, shifts=("camera", "light", "background"), episodes=20, seed=VAL_SEED, tasks=1):
    """How far a shift moves the policy, on the first frame of the same validation seeds (same layout and state),
    levels 1-5 in turn: |f(shifted) - f(standard)| / |f(standard)| of the stem's and the backbone's outputs (image
    and word tokens: not for the language shift), and how far (cm) the first action chunk's gripper path moves (its
    actions' xyz, clipped as sim.step clips them, summed; same flow noise), which these shifts should leave alone.
    Returns {shift: {measure: value}}, and under "flow noise" the path's change under a second noise draw alone."""
    env, policy = sim.PickPlaceEnv(image_size=policy.cfg.image_size, tasks=tasks), policy.eval()
    device = next(policy.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(2, episodes, policy.cfg.chunk, policy.cfg.action_dim, generator=gen)  # (2, E, H_a, A)

    def encode(shift):
        obs = [env.reset(seed=seed + i, options={"shift": shift, "strength": LEVELS[i % len(LEVELS)]})[0]
               for i in range(episodes)]
        batch = obs_to_batch(obs, device)
        with torch.no_grad():
            return batch, policy.encode(batch, vl=True)

    def path(batch, prefix, draw=0):  # (E, 3) metres
        actions = policy.sample_actions(batch, noise[draw].to(device), prefix=prefix)  # (E, H_a, A) raw units
        return actions[:, :, :3].clamp(-sim.MAX_DELTA, sim.MAX_DELTA).sum(1)

    batch0, p0 = encode("standard")
    base = path(batch0, p0)

    def rel(a, b):                                                       # mean |a - b| / |b| over the episodes
        return float(((a - b).norm(dim=1) / b.norm(dim=1)).mean())

    def cm(x):                                                           # mean distance from base, cm
        return float((x - base).norm(dim=1).mean() * 100)
    change = {}
    for shift in shifts:
        batch, p = encode(shift)
        change[shift] = {"stem change": rel(p.img_feat.flatten(1), p0.img_feat.flatten(1)),
                         "backbone change": rel(p.h_vl.flatten(1), p0.h_vl.flatten(1)),
                         "path change (cm)": cm(path(batch, p))}
    change["flow noise"] = {"path change (cm)": cm(path(batch0, p0, draw=1))}
    return change


def attention_shares(policy, conditions=(("standard", 1), ("camera", 1.5)), episodes=20, seed=VAL_SEED, tasks=1):
    """What the expert reads: per layer, the share of its action tokens' attention mass on the prefix's image, word,
    World State (Z^S) and World Prediction (Z^P) tokens and on its own suffix (state and action tokens), averaged
    over heads, action tokens, the flow steps of one chunk and the first frames of `episodes` validation seeds, per
    (shift, strength), recomputed from each layer's queries and keys as scaled_dot_product_attention forms them."""
    env, policy, cfg = sim.PickPlaceEnv(image_size=policy.cfg.image_size, tasks=tasks), policy.eval(), policy.cfg
    device = next(policy.parameters()).device
    rows = []
    for shift, strength in conditions:
        obs = [env.reset(seed=seed + i, options={"shift": shift, "strength": strength})[0] for i in range(episodes)]
        batch, qkv = obs_to_batch(obs, device), []
        hooks = [b.qkv.register_forward_hook(lambda m, i, out: qkv.append(out)) for b in policy.expert.layers]
        with torch.no_grad():
            prefix = policy.encode(batch)
            noise = torch.randn(episodes, cfg.chunk, cfg.action_dim, generator=torch.Generator().manual_seed(seed))
            policy.sample_actions(batch, noise.to(device), prefix=prefix)
        for h in hooks:
            h.remove()
        sizes = prefix_groups(cfg, policy.tokenizer.encode(batch["instruction"])[0].shape[1])
        ends = np.cumsum([0, *sizes.values()])
        groups = {g: slice(a, b) for g, a, b in zip(sizes, ends[:-1], ends[1:])}
        groups["suffix"] = slice(ends[-1], None)
        mass = torch.zeros(cfg.n_layers, ends[-1] + 1 + cfg.chunk)
        for j, out in enumerate(qkv):                                    # flow step j // n_layers, layer j % n_layers
            q, k, _ = out.unflatten(-1, (3, cfg.n_heads, -1)).permute(2, 0, 3, 1, 4)  # each (B, h, 1 + H_a, hd)
            keys = torch.cat([prefix.kv[j % cfg.n_layers][0], k], 2)       # (B, h, Lp + 1 + H_a, hd)
            mask = torch.cat([prefix.mask, torch.ones(episodes, k.shape[2], dtype=torch.bool, device=device)], 1)
            logits = (q @ keys.transpose(-1, -2) / math.sqrt(q.shape[-1])).masked_fill(~mask[:, None, None], -math.inf)
            mass[j % cfg.n_layers] += logits.softmax(-1)[:, :, 1:].mean((0, 1, 2)).cpu()  # the action tokens' queries
        mass /= len(qkv) // cfg.n_layers
        for layer in range(cfg.n_layers):
            rows.append({"condition": f"{shift}" + (f" {strength:g}" if shift != "standard" else ""), "layer": layer,
                         **{g: float(mass[layer, sl].sum()) for g, sl in groups.items()}})
    return rows


def chunk_latency(policies, obs, repeats=30):
    """Median seconds for one action chunk (prefix, then its flow steps), batch 1, warm, each policy in turn."""
    device = next(policies[0].parameters()).device
    batch = obs_to_batch([obs], device)
    sync = torch.cuda.synchronize if device.type == "cuda" else torch.cpu.synchronize  # CUDA returns before the end
    times = [[] for _ in policies]
    for i in range(3 + repeats):                                         # 3 warm-up rounds
        for p, t in zip(policies, times):
            sync()
            t0 = time.perf_counter()
            p.sample_actions(batch)
            sync()
            if i >= 3:
                t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in times]


def matmul_rate(n=1024, repeats=10):
    """FLOP/s of an n x n by n x n float32 matmul here now, median of `repeats`: train.bench's yardstick."""
    a, b, times = torch.randn(n, n), torch.randn(n, n), []
    for _ in range(repeats + 2):                                         # 2 warm-up products
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / np.median(times[2:])


def prefix_groups(cfg, words):
    """The prefix's token groups in their order, and their sizes, with `words` word tokens (padding included)."""
    tokens = cfg.has_world_tokens
    return {"image": cfg.n_views * (cfg.image_size // 2 ** cfg.stem_layers) ** 2, "words": words,
            "Z^S": cfg.n_state_tokens * tokens, "Z^P": cfg.n_pred_tokens * tokens}


def latency(policy, pi05_ckpt):
    if os.path.exists(pi05_ckpt):
        base, name = model.Policy.from_checkpoint(model.load_checkpoint(pi05_ckpt)).deploy(), f"pi05 ({pi05_ckpt})"
    else:
        base = model.Policy(model.ModelConfig(**{**policy.cfg.__dict__, "variant": "pi05"})).deploy()
        name = "pi05 (same size, untrained)"
    obs, _ = sim.PickPlaceEnv().reset(seed=EVAL_SEED)
    rows = [(name, base), (f"{policy.cfg.variant} (deployed)", policy)]
    for n in (256, 1024):  # dense prefixes standing in for GaussianDream's 1024 tokens; untrained, timing only
        cfg = model.ModelConfig(**{**policy.cfg.__dict__, "n_state_tokens": n,
                                   "field_size": max(math.isqrt(n), policy.cfg.field_size)})
        rows.append((f"dense prefix, {n} + {cfg.n_pred_tokens} world tokens (untrained)", model.Policy(cfg).deploy()))
    t = chunk_latency([p.to(next(policy.parameters()).device) for _, p in rows], obs)
    print("| policy | prefix tokens | ms / action chunk | ratio |\n|---|---|---|---|")
    for (n, p), ti in zip(rows, t):
        words = p.tokenizer.encode([obs["instruction"]])[0].shape[1]
        print(f"| {n} | {sum(prefix_groups(p.cfg, words).values())} | {ti * 1e3:.1f} | {ti / t[0]:.2f} |")


# ---------------------------------------------------------------- part 2: tables and charts made from reports
def print_table(report):
    """The report's table: per condition its success, interval, per-level success and outcome counts; with more
    than one task, then each task's success and wrong-target shares over all conditions."""
    rows = [{"condition": "**Overall**" if shift == "overall" else shift, "success": f"{100 * r['success']:.1f}",
             "95% CI": f"{100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}", "episodes": r["episodes"],
             **{f"L{x}": f"{100 * r['levels'][str(x)]:.0f}" if str(x) in r["levels"] else "" for x in report["levels"]},
             **{f"#{o}": n for o, n in r["outcomes"].items()}} for shift, r in report["rates"].items()]
    print(markdown(rows))
    tasks = list(dict.fromkeys(tuple(e["task"]) for e in report["episodes"]))
    if len(tasks) > 1:                                                   # grounding: which task went wrong how
        outcomes = {t: [e["outcome"] for e in report["episodes"] if tuple(e["task"]) == t] for t in tasks}
        print(markdown([{"task": " -> ".join(t), "episodes": len(m), **{f"{o} %": 100 * m.count(o) / len(m)
                                                                      for o in sim.OUTCOMES}}
                        for t, m in outcomes.items()]))


def compare(paths, chart=None):
    """The main table from evaluation reports (JSON): success per condition for each run label (the variant and its
    recipe changes, train.run_label), mean over its seeds, with a 95% Wilson interval over all pooled episodes, and
    the last label minus the first paired by training seed (mean +- standard error over the seeds both have); with
    three labels or more, every later label minus the first (the ablation table); then standard success per task
    and the wrong-object-or-plate rate, seeds pooled. Writes the bar chart PNG if `chart`. Returns markdown."""
    reports = [read_report(p) for p in paths]
    if any("sweep" in r for r in reports):
        return curves(reports, chart)
    protocol = {(tuple(r["levels"]), r["exec_steps"]) for r in reports}
    if len(protocol) > 1:
        raise ValueError(f"reports of different protocols (levels, exec_steps) {sorted(protocol)} cannot be pooled")
    by_seed = runs_by_seed(reports)
    variants = list(by_seed)
    shifts = [s for s in [*sim.SHIFTS, "overall"] if all(s in r["rates"] for r in reports)]
    pooled = [x for x in shifts if x not in ("standard", "overall")] or ["standard"]  # as evaluate() pools
    cell = {}
    for v in variants:
        mine = [r for r in reports if r["run"] == v]
        for s in shifts:
            kept = pooled if s == "overall" else [s]
            eps = [e["success"] for r in mine for e in r["episodes"] if e["shift"] in kept]
            cell[v, s] = (np.mean([r["rates"][s]["success"] for r in mine]), *wilson(sum(eps), len(eps)), len(eps))
    pairs = {v: sorted(set(by_seed[variants[0]]) & set(by_seed[v])) for v in variants[1:]}
    if len(variants) > 1 and not pairs[variants[-1]]:
        raise ValueError(f"{variants[-1]!r} and {variants[0]!r} share no training seed: nothing to pair")

    def diff(v, s):                                                      # label v minus the first, paired by seed
        return mean_se([by_seed[v][k]["rates"][s]["success"] - by_seed[variants[0]][k]["rates"][s]["success"]
                        for k in pairs[v]], sign=True)
    lines = main_table(cell, variants, shifts, {v: len(by_seed[v]) for v in variants}, pairs, diff)
    if len(variants) > 2:                        # the ablation table: every label against the first, paired by seed
        lines += ["", markdown([{f"minus {variants[0]}, paired by seed": v, "seeds": len(pairs[v]),
                                 **{s: diff(v, s) for s in shifts}} for v in variants[1:]])]
    lines += task_table(reports, variants)
    if chart:
        draw_chart(chart, cell, variants, shifts)
    return "\n".join(lines)


def runs_by_seed(reports):
    """{run label: {training seed: report}}, labels in first-seen order; a ValueError for a seed given twice."""
    runs = {}
    for r in reports:
        if r["train_seed"] in runs.setdefault(r["run"], {}):
            raise ValueError(f"{r['run']!r} has two reports of one training seed: pass each run once")
        runs[r["run"]][r["train_seed"]] = r
    return runs


def main_table(cell, variants, shifts, seeds, pairs, diff):
    """The main table as markdown lines: per condition each label's mean success (Wilson interval, episodes), and
    the last label minus the first, paired by seed."""
    n = len(pairs[variants[-1]]) if len(variants) > 1 else 0
    rows = []
    for s in shifts:
        row = {"condition": "**Overall**" if s == "overall" else s}
        for v in variants:
            mean, lo, hi, k = cell[v, s]
            label = f"{v} ({seeds[v]} seed{'s' * (seeds[v] > 1)})"
            row[label] = f"{100 * mean:.1f} ({100 * lo:.0f}-{100 * hi:.0f}, n={k})"
        if n:
            row[f"{variants[-1]} - {variants[0]} (paired, {n} seed{'s' * (n > 1)})"] = diff(variants[-1], s)
        rows.append(row)
    return [markdown(rows)]


def task_table(reports, variants):
    """Markdown lines: standard success per task and the wrong-object-or-plate rate of each label, seeds pooled
    (the grounding bar); none when a label has no standard episodes."""
    standard = {v: [e for r in reports if r["run"] == v for e in r["episodes"] if e["shift"] == "standard"]
                for v in variants}
    if not all(standard.values()):
        return []
    rows, name = [], "standard, seeds pooled"
    for t in sim.TASKS:
        hits = {v: [e["success"] for e in standard[v] if tuple(e["task"]) == t] for v in variants}
        if any(hits.values()):
            rows.append({name: " -> ".join(t), **{v: share(sum(h), len(h)) for v, h in hits.items()}})
    rows.append({name: "wrong object or plate", **{v: share(sum(e["outcome"] in ("wrong_object", "wrong_plate")
                                                                for e in standard[v]), len(standard[v]))
                                                   for v in variants}})
    return ["", markdown(rows)]


def share(k, n):
    """k of n as a table cell: "40% (2/5)", "-" for none."""
    return f"{100 * k / n:.0f}% ({k}/{n})" if n else "-"


def draw_chart(path, cell, variants, shifts):
    """A bar chart PNG (OpenCV) of each label's mean success per condition, with its 95% Wilson interval."""
    import cv2
    bar, gap, h, left, top = 20, 24, 200, 56, 10
    yt, w = nice_ticks(0, 100), len(shifts) * (len(variants) * bar + gap)
    img = np.full((h + 50, left + w + 1, 3), 255, np.uint8)

    def y(p):                                                            # success -> pixel row
        return int(round(top + h - h * p))
    img, _ = axes(img, yt, lambda p: y(p / 100), left, left + w, "success (%)", variants)
    for i, s in enumerate(shifts):
        x0 = left + i * (len(variants) * bar + gap)
        for j, v in enumerate(variants):
            mean, lo, hi = cell[v, s][:3]
            x, mid = x0 + j * bar, x0 + j * bar + bar // 2 - 1
            cv2.rectangle(img, (x, y(mean)), (x + bar - 2, top + h), COLOURS[j % len(COLOURS)], -1)
            cv2.line(img, (mid, y(lo)), (mid, y(hi)), (0, 0, 0), 1)     # the Wilson interval, whiskers
            for p in (lo, hi):
                cv2.line(img, (mid - 3, y(p)), (mid + 3, y(p)), (0, 0, 0), 1)
        text(img, s, x0, h + 28, 0.3)
    write_png(path, img)


def curves(reports, chart=None):
    """Robustness curves from sweep reports (and, optionally, the decoded world along the sweep, the world_<shift>.json
    files of --visualize --sweep): per strength each label's mean success +- standard error over its seeds and the
    last label minus the first, paired by seed; then per label s50 (the strength at which success first falls to
    half its standard success, interpolated linearly; the largest strength if it never does) and the normalised
    area (the mean of success / standard success over [0, largest strength], trapezoids), paired the same way.
    Writes the chart (and <chart>_world.png with the world) when `chart` is given. Returns the tables as markdown."""
    world_reports = [r for r in reports if "rows" in r]
    reports = [r for r in reports if "rows" not in r]
    grid = {(r.get("sweep"), tuple(r.get("strengths", ()))) for r in reports}
    if len(grid) > 1 or None in {g[0] for g in grid}:
        raise ValueError(f"sweep reports of one shift and one grid are needed, got {sorted(grid, key=str)}")
    (shift, strengths), = grid
    runs = runs_by_seed(reports)
    variants = list(runs)
    first, last = variants[0], variants[-1]
    seeds = sorted(set(runs[first]) & set(runs[last]))
    for k in seeds:                                                      # paired arms ran the same episodes
        if {e["seed"] for e in runs[first][k]["episodes"]} != {e["seed"] for e in runs[last][k]["episodes"]}:
            raise ValueError(f"seed {k}: {first!r} and {last!r} ran different episodes; pair them on the same seeds")
    xs = np.array(strengths, float)
    success = {v: {k: np.array([r["rates"][f"{x:g}"]["success"] for x in strengths]) for k, r in runs[v].items()}
               for v in variants}
    points = [{f"{shift} strength": f"{x:g}",
               **{f"{v} ({len(runs[v])} seeds)": mean_se([success[v][k][i] for k in runs[v]]) for v in variants},
               f"{last} - {first} (paired, {len(seeds)} seeds)":
                   mean_se([success[last][k][i] - success[first][k][i] for k in seeds], sign=True)}
              for i, x in enumerate(strengths)]
    summary = []
    for name, f in {"s50": s50, "normalised area": normalised_area}.items():
        value = {v: {k: f(xs, y) for k, y in success[v].items()} for v in variants}
        summary.append({"summary": name, **{v: mean_se([value[v][k] for k in runs[v]], 1) for v in variants},
                        f"{last} - {first} (paired)": mean_se([value[last][k] - value[first][k] for k in seeds], 1,
                                                              sign=True)})
    lines = [markdown(points), "", markdown(summary)]
    series = [(v, np.mean(list(success[v].values()), 0), se(list(success[v].values()))) for v in variants]
    img, _ = draw_curves(xs, series, f"{shift} strength", "success")
    if chart:
        write_png(chart, img)
    if world_reports:
        table, world_img = world_table(world_reports)
        lines += table
        if chart:                                                        # the world beside the success curve
            write_png(chart.replace(".png", "_world.png"), np.hstack([img, world_img]))
    return "\n".join(lines)


def world_table(reports):
    """The decoded world's errors against strength (world_<shift>.json files), mean +- standard error over seeds:
    markdown lines, and their chart (each error / its standard value)."""
    strengths = sorted({r["strength"] for w in reports for r in w["rows"]})
    pick = {"object depth L1 (cm)": ("current", "depth L1 object (cm)"),
            "table depth L1 (cm)": ("current", "depth L1 table (cm)"),
            "flow EPE t+2 / no motion's": ("future t+2", None)}
    value = {m: [] for m in pick}
    for w in reports:
        for m, (render, key) in pick.items():
            rows = {r["strength"]: r for r in w["rows"] if r["render"] == render}
            value[m].append([rows[x][key] if key else rows[x]["flow EPE (cm)"] / rows[x]["no-motion EPE (cm)"]
                             for x in strengths])
    rows = [{f"{reports[0]['sweep']} strength ({len(reports)} seeds)": f"{x:g}",
             **{m: mean_se([s[i] for s in value[m]], 1) for m in pick}} for i, x in enumerate(strengths)]
    ratio = {m: np.array(v) / np.array(v)[:, :1] for m, v in value.items()}
    series = [(m, r.mean(0), se(r)) for m, r in ratio.items()]
    return ["", markdown(rows)], draw_curves(np.array(strengths), series, f"{reports[0]['sweep']} strength",
                              "error / its standard value", top=None)[0]


def s50(xs, y):
    """The strength at which success y (at strengths xs, xs[0] = 0 standard) first falls to half of y[0], by
    linear interpolation; xs[-1] if it never does; nan without standard success (no half to fall to)."""
    if y[0] <= 0:
        return float("nan")
    half = y[0] / 2
    for i in range(1, len(xs)):
        if y[i] <= half:
            return float(xs[i - 1] + (xs[i] - xs[i - 1]) * (y[i - 1] - half) / (y[i - 1] - y[i]))
    return float(xs[-1])


def normalised_area(xs, y):
    """The mean of success / standard success y / y[0] over [0, xs[-1]] (trapezoids); nan without standard success."""
    return np.trapezoid(y / y[0], xs) / xs[-1] if y[0] > 0 else float("nan")


def se(rows):
    """Standard error over the first axis (0 for one row)."""
    rows = np.asarray(rows, float)
    return rows.std(0, ddof=1) / math.sqrt(len(rows)) if len(rows) > 1 else np.zeros(rows.shape[1:])


def mean_se(values, scale=100, sign=False):
    """"mean +- standard error" of values ("-" for none) times scale (100: fractions as points, 1 decimal; else 2),
    with its sign if sign (a paired difference)."""
    v = np.asarray(values, float) * scale
    if not len(v):
        return "-"
    d = 1 if scale == 100 else 2
    mean = round(float(v.mean()), d) + 0.0                               # + 0.0: -0.0 prints as 0.0
    return (f"{mean:+.{d}f}" if sign else f"{mean:.{d}f}") + (f" +- {float(se(v)):.{d}f}" if len(v) > 1 else "")


def draw_curves(xs, series, xlabel, ylabel, top=1.0):
    """A line chart (OpenCV, BGR): each series' mean against xs, a dot at each point, a +-1 standard error band.
    series: [(label, mean, se)]; top: the y axis's top (None: the data's, up to a tick). Returns the image and the
    boxes (x0, y0, x1, y1) of the plot (with its dots' margin) and of each label, all that is drawn in colour."""
    import cv2
    w, h, left, y0 = 420, 240, 56, 10
    xt, yt = nice_ticks(xs[0], xs[-1], 6), nice_ticks(0, top or float(max((m + e).max() for _, m, e in series)))
    img = np.full((h + 70, left + w + 4, 3), 255, np.uint8)

    def px(x):                                                           # data -> pixel column, row
        return int(round(left + w * (x - xt[0]) / (xt[-1] - xt[0])))

    def py(y):
        return int(round(y0 + h - h * min(max(y, 0), yt[-1]) / yt[-1]))  # clipped to the plot
    img, boxes = axes(img, yt, py, left, left + w, ylabel, [s[0] for s in series])
    for x in xt:
        text(img, f"{x:g}", px(x), y0 + h + 16, align=0.5)
    text(img, xlabel, left + w // 2, y0 + h + 40, 0.45, align=0.5)
    for j, (_, mean, err) in enumerate(series):
        c, points = COLOURS[j % len(COLOURS)], np.array([[px(x), py(y)] for x, y in zip(xs, mean)], np.int32)
        band = np.array([[px(x), py(y)] for x, y in [*zip(xs, mean + err), *zip(xs[::-1], (mean - err)[::-1])]])
        layer = img.copy()
        cv2.fillPoly(layer, [band.astype(np.int32)], tuple(int(0.35 * v + 0.65 * 255) for v in c))
        img = np.minimum(img, layer)
        cv2.polylines(img, [points], False, c, 2)
        for p in points:
            cv2.circle(img, (int(p[0]), int(p[1])), 3, c, -1)
    return img, [(left - 3, y0 - 3, left + w + 3, y0 + h + 3), *boxes]


def nice_ticks(lo, hi, n=5):
    """Ticks at a round step, 1, 2 or 5 times a power of ten (about n steps), from lo down to a tick to hi up to one."""
    unit = 10 ** math.floor(math.log10((hi - lo) / n))
    step = next(m * unit for m in (1, 2, 5, 10) if m * unit >= (hi - lo) / n * (1 - 1e-9))
    return [round(k * step, 10) for k in range(math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9) + 1)]


def text(img, s, x, y, scale=0.35, colour=(0, 0, 0), align=0.0):
    """s on the baseline y from column x (align 0.5: centred on x, 1: ending at x)."""
    import cv2
    w = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
    cv2.putText(img, s, (x - int(w * align), y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1)


def axes(img, ticks, py, x0, x1, title, labels):
    """The frame (columns x0..x1), a grid line and value at each y tick, the y title upwards beside them; widening the
    image, the legend right of it, each label after a line of its colour. Returns it and the labels' boxes."""
    import cv2
    for y in ticks:
        cv2.line(img, (x0, py(y)), (x1, py(y)), (225, 225, 225), 1)
        text(img, f"{y:g}", x0 - 6, py(y) + 4, align=1)
    cv2.rectangle(img, (x0, py(ticks[-1])), (x1, py(ticks[0])), (0, 0, 0), 1)
    patch = np.full((16, len(img), 3), 255, np.uint8)                    # the title across, then turned upwards
    text(patch, title, len(img) - 1 - (py(ticks[0]) + py(ticks[-1])) // 2, 12, 0.45, align=0.5)
    img[:, 4:20] = np.minimum(img[:, 4:20], np.rot90(patch))
    sizes, x, y = [cv2.getTextSize(v, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0] for v in labels], x1 + 12, py(ticks[-1])
    img = np.hstack([img, np.full((len(img), x + 30 + max(w for w, _ in sizes) - img.shape[1], 3), 255, np.uint8)])
    for j, (label, (w, h)) in enumerate(zip(labels, sizes)):
        cv2.line(img, (x, y + 22 * j + h // 2), (x + 16, y + 22 * j + h // 2), COLOURS[j % len(COLOURS)], 2)
        text(img, label, x + 22, y + 22 * j + h, 0.45, COLOURS[j % len(COLOURS)])
    return img, [(x - 2, y + 22 * j, x + 22 + w, y + 22 * j + h + 7) for j, (w, h) in enumerate(sizes)]  # 2: line


def markdown(rows):
    """A list of dicts -> a markdown table, one column per key seen (blank where a row lacks it), floats to 3 digits."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    cell = [[(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k])) if k in r else "" for k in keys] for r in rows]
    return "\n".join([f"| {' | '.join(keys)} |", "|---" * len(keys) + "|"] + [f"| {' | '.join(c)} |" for c in cell])


# ------------------------------------------------------------------ plumbing: files, threads, after training, the CLI
def write_video(path, frames, success, fps=10):
    import cv2
    h, w = frames[0].shape[:2]
    scale = max(1, 256 // h)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w * scale, h * scale))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {path}")
    for f in frames:
        big = cv2.resize(f[..., ::-1], (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
        colour = (0, 200, 0) if success else (0, 0, 220)
        cv2.putText(big, "success" if success else "failure", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2)
        writer.write(big)
    writer.release()


def write_file(path, data):
    """bytes to path (its folder made if missing) by a temp file and a rename: no half report or picture, ever."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "wb") as f:
        f.write(data)
    os.replace(path + ".tmp", path)


def write_json(path, obj):
    write_file(path, json.dumps(obj, indent=1).encode())
    return obj


def write_png(path, img):
    """A BGR image as PNG."""
    import cv2
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the picture {path}")
    write_file(path, data.tobytes())


def read_report(path):
    """A report.json of evaluate (or a world_<shift>.json of --visualize --sweep), or a ValueError naming the file."""
    try:
        with open(path) as f:
            report = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a readable JSON report ({e})") from e
    need = ("rows", "sweep") if isinstance(report, dict) and "rows" in report else (
        "run", "train_seed", "episodes", "rates", "exec_steps", *(() if "sweep" in report else ("levels",)))
    if not isinstance(report, dict) or any(k not in report for k in need):
        raise ValueError(f"{path} is not an evaluation report (it lacks {', '.join(need)}); write one with: "
                         "python evaluate.py --shift all --out <folder>")
    return report


def report_meta(ckpt, path):
    """What a report records of its checkpoint; compare() groups reports by "run" (train.run_label)."""
    tc = ckpt["train_config"]
    return {"variant": ckpt["model_config"]["variant"], "run": ckpt["run"], "ckpt": path, "train_seed": tc["seed"],
            "train_steps": ckpt["step"], "base_sha256": None if tc["from_scratch"] else tc["base_sha256"]}


def free_cores(sample=0.1, stat="/proc/stat"):
    """The thread count for this machine now: its cores minus those busy with other work, sampled over `sample`
    seconds before any of ours runs (/proc/stat; else the load average), at most torch's default; OMP_NUM_THREADS
    pins it. A pool sharing a core with another program is slower than one thread (results/README.md, "Speed")."""
    n = os.cpu_count() or 1
    if "OMP_NUM_THREADS" in os.environ or torch.get_num_threads() == 1:
        return torch.get_num_threads()
    try:
        def jiffies():                                                    # (busy, all) of every core so far
            with open(stat) as f:
                v = [int(x) for x in f.readline().split()[1:8]]
            return sum(v) - v[3] - v[4], sum(v)                           # idle and iowait are not busy
        (b0, a0), _, (b1, a1) = jiffies(), time.sleep(sample), jiffies()
        busy = n * (b1 - b0) / max(a1 - a0, 1)
    except OSError:                                                      # no /proc: the load average, if any
        busy = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return max(1, min(torch.get_num_threads(), n - round(busy)))


def after_training(ckpt_path):
    """What train.py runs at the end: a short standard evaluation (the run's eval_episodes, as its checkpoint was
    configured, so a resumed run keeps its own) and, for variants with a head, the decoded-world figure."""
    ckpt = model.load_checkpoint(ckpt_path)
    policy, episodes = model.Policy.from_checkpoint(ckpt), ckpt["train_config"]["eval_episodes"]
    if episodes > 0:
        out_dir = os.path.join(os.path.dirname(ckpt_path), "eval")
        print_table(evaluate(policy.deploy(), ["standard"], episodes, EVAL_SEED, LEVELS, EXEC_STEPS, out_dir, videos=1,
                             meta=report_meta(ckpt, ckpt_path), tasks=ckpt["train_config"]["tasks"]))
    if policy.head is not None:
        print("figure:", world_figure(policy, os.path.dirname(ckpt_path)))


class Parser(argparse.ArgumentParser):
    """argparse, but a bad flag or value exits 2 with one line (no usage dump); train.py parses with it too."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def check_device(name):
    """ValueError unless `name` is a device this machine has: cpu, or cuda[:N] where CUDA is present."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise ValueError(f"unknown device {name!r}; valid: cpu, cuda, cuda:<index>")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: this machine has no CUDA device; valid here: cpu")


def check_out(path, make=True):
    """ValueError unless `path` is, or can be made, a writable folder; make: makes it, so that one that cannot be
    made is refused whatever os.access says (else this creates nothing)."""
    there = os.path.abspath(path)
    while not os.path.exists(there):                                     # the nearest part that exists
        there = os.path.dirname(there)
    if not os.path.isdir(there):
        raise ValueError(f"output folder {path}: {there} is a file, not a folder")
    try:
        os.makedirs(there := path if make else there, exist_ok=True)     # not make: there exists, nothing is made
    except OSError as e:
        raise ValueError(f"output folder {path} cannot be made ({e.strerror or e})") from e
    if not os.access(there, os.W_OK):
        raise ValueError(f"output folder {path}: {there} cannot be written")


def parse_args(argv=None):
    """The command line, checked: a bad value exits 2 with one line naming it and the valid choices."""
    p = Parser(description="Evaluate a trained policy in closed loop.")
    p.add_argument("--shift", default="standard", help=f"one of {', '.join(sim.SHIFTS)}, or all")
    p.add_argument("--ckpt", default=None, help=f"checkpoint or policy file written by train.py (default "
                   f"{DEFAULT_CKPT}, or the shipped {SHIPPED_CKPT} until python train.py has written it)")
    p.add_argument("--expert", action="store_true", help="evaluate the scripted expert instead of a checkpoint")
    p.add_argument("--tasks", type=int, default=len(sim.TASKS), help=f"the expert's scene: tasks 1..{len(sim.TASKS)} "
                   "(a checkpoint is evaluated on the tasks it was trained on)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per condition, spread over the levels")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help=f"first episode seed (validation: {VAL_SEED})")
    p.add_argument("--strength", type=float, default=None, help=f"one strength of --shift in (0, {sim.MAX_STRENGTH}] "
                   "(default: the levels 1-5 pooled)")
    p.add_argument("--sweep", default=None, metavar="SHIFT", help="the robustness curve of one shift: --episodes at "
                   "each of --strengths, in one report")
    p.add_argument("--strengths", default="0,0.5,1,1.5,2,2.5,3", help="the sweep's strengths, comma-separated "
                   "(0: standard)")
    p.add_argument("--exec-steps", type=int, default=EXEC_STEPS, help="actions executed per predicted chunk")
    p.add_argument("--batch", type=int, default=50, help="episodes stepped together (1: one at a time)")
    p.add_argument("--videos", type=int, default=3, help="MP4s of the first episodes of each condition")
    p.add_argument("--out", default="", help="output folder (default: runs/<ckpt folder name>/eval_<shift>, or "
                   "/world with --visualize)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--visualize", action="store_true", help="the decoded-world figure and its errors on held-out "
                   "frames (world_metrics), then stop")
    p.add_argument("--probe", action="store_true", help="how far camera, light and background move the stem's and "
                   "the backbone's features and the first action chunk (feature_change), then stop")
    p.add_argument("--latency", action="store_true", help="time one action chunk against pi05 and stop")
    p.add_argument("--pi05-ckpt", default="results/main/pi05_s0/policy.pt", help="baseline policy for --latency")
    p.add_argument("--compare", nargs="+", metavar="REPORT", help="print the main table from report.json files "
                   "(baseline variant first), write --chart if given, then stop")
    p.add_argument("--chart", default="", help="bar chart PNG written by --compare")
    args = p.parse_args(argv)
    check_args(p, args)
    return args


def check_args(p, args):
    """parse_args' checks: p.error (exit 2, one line) names the first bad value; --strengths becomes numbers."""
    if args.shift != "all" and args.shift not in sim.SHIFTS:
        p.error(f"unknown shift {args.shift!r}; valid: {', '.join(sim.SHIFTS)}, all")
    if args.sweep is not None and args.sweep not in sim.SHIFTS[1:]:
        p.error(f"unknown --sweep shift {args.sweep!r}; valid: {', '.join(sim.SHIFTS[1:])}")
    if args.strength is not None and args.shift in ("standard", "all"):
        p.error(f"--strength needs one shift of {', '.join(sim.SHIFTS[1:])}, got --shift {args.shift}")
    try:
        args.strengths = [float(x) for x in args.strengths.split(",")]
    except ValueError:
        p.error(f"--strengths must be comma-separated numbers, got {args.strengths!r}")
    if args.strength is not None and not 0 < args.strength <= sim.MAX_STRENGTH:
        p.error(f"--strength must be in (0, {sim.MAX_STRENGTH}], got {args.strength:g}")
    if not all(0 <= x <= sim.MAX_STRENGTH for x in args.strengths):
        p.error(f"--strengths must lie in [0, {sim.MAX_STRENGTH}] (0: standard), got {args.strengths}")
    for name, value, lo, hi in (("episodes", args.episodes, 1, None), ("seed", args.seed, 0, None),
                                ("exec-steps", args.exec_steps, 1, None), ("batch", args.batch, 1, None),
                                ("videos", args.videos, 0, None), ("tasks", args.tasks, 1, len(sim.TASKS))):
        if value is not None and (value < lo or (hi is not None and value > hi)):
            p.error(f"--{name} must be {f'in {lo}..{hi}' if hi else f'>= {lo}'}, got {value}")
    if args.expert and (args.visualize or args.latency):
        p.error("--expert evaluates the scripted expert; --visualize and --latency need a checkpoint")
    if args.tasks != len(sim.TASKS) and not args.expert:
        p.error("--tasks sets the expert's scene; a checkpoint is evaluated on the tasks it was trained on")
    try:
        check_device(args.device)
        check_out(args.out or ".", make=False)             # made by main, once the inputs are read
    except ValueError as e:
        p.error(str(e))


def main(argv=None):
    args = parse_args(argv)
    if args.sweep or args.strength:                                      # a curve, or one strength of one shift
        args.shift, args.strengths = args.sweep or args.shift, args.strengths if args.sweep else [args.strength]
    tag = "world" if args.visualize else f"sweep_{args.sweep}" if args.sweep else f"eval_{args.shift}" + (
        f"_s{args.strength:g}" if args.strength else "")
    try:
        if args.compare:
            print(compare(args.compare, args.chart))
            return 0
        torch.set_num_threads(free_cores())
        if args.ckpt is None and not args.expert:
            args.ckpt = DEFAULT_CKPT if os.path.exists(DEFAULT_CKPT) else SHIPPED_CKPT
            if args.ckpt == SHIPPED_CKPT:
                print(f"no {DEFAULT_CKPT} yet: evaluating the shipped {SHIPPED_CKPT} (python train.py trains your own)")
        out = args.out or os.path.join("runs", "expert" if args.expert else os.path.basename(os.path.dirname(
            os.path.abspath(args.ckpt))), tag)
        if not args.expert:
            policy = model.Policy.from_checkpoint(ckpt := model.load_checkpoint(args.ckpt))
            if args.exec_steps > policy.cfg.chunk:
                raise ValueError(f"--exec-steps must be in 1..{policy.cfg.chunk} (the chunk), got {args.exec_steps}")
        if not (args.probe or args.latency):                             # they write nothing
            check_out(out)                                               # made before the first episode
        if args.visualize:                                               # along the sweep: the world's errors alone
            if not args.sweep:
                print("figure:", world_figure(policy, out), "and the decoded Gaussians as .ply files beside it")
            rows = [{**({"strength": x} if args.sweep else {}), **r} for x in (args.strengths if args.sweep else [0])
                    for r in world_metrics(policy, shift=args.sweep if x else "standard", strength=x or 1)]
            print(markdown(write_json(os.path.join(out, f"world_{args.sweep}.json" if args.sweep else "world.json"), {
                "ckpt": args.ckpt, "train_seed": ckpt["train_config"]["seed"], "rows": rows,
                **({"sweep": args.sweep} if args.sweep else {})})["rows"]))
            return 0
    except (FileNotFoundError, ValueError) as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    if args.expert:
        run(None, args, out, meta={"variant": "expert", "run": "expert"}, tasks=args.tasks)
        return 0
    tasks, policy = ckpt["train_config"]["tasks"], policy.deploy().to(args.device)
    if args.probe:
        print(markdown([{"shift": k, **v} for k, v in feature_change(policy, tasks=tasks).items()]))
        print("\nShare of the expert's attention mass (action tokens' queries):\n")
        print(markdown(attention_shares(policy, tasks=tasks)))
    elif args.latency:
        latency(policy, args.pi05_ckpt)
    else:
        run(policy, args, out, meta=report_meta(ckpt, args.ckpt), tasks=tasks)
    return 0


def run(policy, args, out, meta, tasks):
    """The closed-loop evaluation asked for, the levels pooled per shift or a sweep of strengths; prints its table."""
    t0, exec_steps = time.perf_counter(), args.exec_steps if policy is not None else 1
    if args.sweep or args.strength:
        report = sweep(policy, args.shift, args.strengths, args.episodes, args.seed, exec_steps, out, args.videos,
                       args.batch, meta, tasks)
        print(markdown([{"strength": k, "success": r["success"], "episodes": r["episodes"]}
                        for k, r in report["rates"].items()]))
    else:
        report = evaluate(policy, list(sim.SHIFTS) if args.shift == "all" else [args.shift], args.episodes, args.seed,
                          LEVELS, exec_steps, out, args.videos, args.batch, meta=meta, tasks=tasks)
        print_table(report)
    print(f"report: {os.path.join(out, 'report.json')} ({len(report['episodes'])} episodes in "
          f"{time.perf_counter() - t0:.0f} s, {args.batch} at a time)")


if __name__ == "__main__":
    sys.exit(main())
