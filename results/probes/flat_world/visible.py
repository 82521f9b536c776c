"""Scratch: share of each rendered view's compositing weight carried by the wrist view's own Gaussians."""
import sys, json
import numpy as np, torch
sys.path.insert(0, ".")
import evaluate, losses, model, sim, splat
torch.set_num_threads(1)
for path in sys.argv[1:]:
    w = "ema" if path.endswith("policy.pt") else "model"
    policy = model.Policy.from_checkpoint(model.load_checkpoint(path), w).eval(); cfg = policy.cfg
    eps = sim.load_demos(sim.collect(4, seed=evaluate.VAL_SEED, out_dir="data/world_val", image_size=cfg.image_size,
                                     camera_jitter=False, verbose=False))
    share = {0: [], 1: []}
    for ep in eps:
        ts = np.arange(0, len(ep["state"]), 4)
        batch = evaluate.obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                                        "instruction": ep["instruction"]} for t in ts], "cpu")
        with torch.no_grad():
            world = policy.decode_world(policy.encode(batch), batch, torch.arange(len(ts)))
            g = losses.per_view(world, cfg.n_views); N = g["means"].shape[1]
            ind = torch.zeros(N, 3); ind[N // 2:, 0] = 1; ind[:, 1] = 1   # R: wrist Gaussians' weight, G: all
            K = torch.from_numpy(ep["K"][ts]).flatten(0, 1); vm = torch.from_numpy(ep["viewmat"][ts]).flatten(0, 1)
            rgb, _, _ = splat.rasterize(g["means"], g["quats"], g["scales"], g["opacities"], ind.expand(len(K), N, 3),
                                        vm, K, 64, 64)
            valid = torch.from_numpy(ep["valid"][ts]).flatten(0, 1)
            for v in range(2):
                r = rgb[v::2]; m = valid[v::2]
                share[v].append(float(r[..., 0][m].sum() / r[..., 1][m].sum().clamp(min=1e-9)) if r.shape[-1] == 3 else
                                float(r[:, 0][m].sum() / r[:, 1][m].sum().clamp(min=1e-9)))
    print(json.dumps({"ckpt": path, "agentview: wrist-G weight share": round(np.mean(share[0]), 3),
                      "wrist view: wrist-G weight share": round(np.mean(share[1]), 3)}))
