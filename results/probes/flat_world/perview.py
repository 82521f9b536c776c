"""Scratch: current-world render errors split by view (0 agentview, 1 wrist), as evaluate.world_metrics.
usage: python logs/perview.py CKPT [ema|model]"""
import json, math, sys
import numpy as np, torch
sys.path.insert(0, ".")
import evaluate, losses, model, sim
torch.set_num_threads(1)
path, w = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "ema")
ckpt = model.load_checkpoint(path)
policy = model.Policy.from_checkpoint(ckpt, w).eval()
cfg = policy.cfg
eps = sim.load_demos(sim.collect(4, seed=evaluate.VAL_SEED, out_dir="data/world_val", image_size=cfg.image_size,
                                 camera_jitter=False, verbose=False))
S = {}
def acc(k, x, m):
    m = m.expand_as(x); s = S.setdefault(k, [0.0, 0]); s[0] += float(x[m].sum()); s[1] += int(m.sum())
for ep in eps:
    ts = np.arange(0, len(ep["state"]), 4)
    batch = evaluate.obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                                    "instruction": ep["instruction"]} for t in ts], "cpu")
    with torch.no_grad():
        world = policy.decode_world(policy.encode(batch), batch, torch.arange(len(ts)))
        V = cfg.n_views; N = world["means"].shape[1]
        for src in ("all", "own"):  # own: each view rendered with only its own Gaussians
            tgt = {"rgb": torch.from_numpy(ep["rgb"][ts]).flatten(0, 1).permute(0, 3, 1, 2).float() / 255,
                   "K": torch.from_numpy(ep["K"][ts]).flatten(0, 1), "viewmat": torch.from_numpy(ep["viewmat"][ts]).flatten(0, 1)}
            g = losses.per_view(world, V)
            if src == "own":
                g = {k: v.unflatten(1, (V, N // V)) for k, v in g.items()}  # (B*V, V, n, ...)
                idx = torch.arange(len(ts) * V) % V
                g = {k: v[torch.arange(len(v)), idx] for k, v in g.items()}
            rgb, depth, alpha = losses.render(g, tgt)
            seg = torch.from_numpy(ep["seg"][ts]).flatten(0, 1)[:, None]
            valid = torch.from_numpy(ep["valid"][ts]).flatten(0, 1)[:, None]
            derr = (depth - torch.from_numpy(ep["depth"][ts]).flatten(0, 1)[:, None]).abs() * 100
            view = (torch.arange(len(derr)) % V)[:, None, None, None]
            for v in range(V):
                for region, mask in (("obj", valid & (seg > 0)), ("tab", valid & (seg == 0))):
                    acc(f"{src}_v{v}_{region}_depthcm", derr, mask & (view == v))
                    acc(f"{src}_v{v}_{region}_pixshare", torch.ones_like(derr), mask & (view == v))
tot = {k: S[k][1] for k in S if k.endswith("pixshare")}
out = {"ckpt": path, "w": w, "step": ckpt.get("step")}
for k, (s, n) in S.items():
    out[k] = round(s / max(n, 1), 2) if not k.endswith("pixshare") else n
print(json.dumps(out))
