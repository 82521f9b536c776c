"""Probe: current object/table depth L1 (cm) per view, and each view's weight drawn by its own Gaussians."""
import sys, torch, numpy as np
sys.path.insert(0, '.')
import evaluate, losses, model, sim
policy = model.Policy.from_checkpoint(model.load_checkpoint(sys.argv[1])).eval()
cfg = policy.cfg
eps = sim.load_demos(sim.collect(4, seed=evaluate.VAL_SEED, out_dir="data/world_val", image_size=cfg.image_size,
                                 camera_jitter=False, verbose=False))
acc = {}
for ep in eps:
    ts = np.arange(0, len(ep["state"]), 4)
    batch = evaluate.obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                                    "instruction": ep["instruction"]} for t in ts], "cpu")
    with torch.no_grad():
        world = policy.decode_world(policy.encode(batch), batch, torch.arange(len(ts)))
        n = world["means"].shape[1] // cfg.n_views
        for v in range(cfg.n_views):
            for own in (False, True):
                g = {k: world[k] for k in losses.GAUSS}
                if own:
                    g = {k: x[:, v * n:(v + 1) * n] for k, x in g.items()}
                tgt = {"rgb": torch.from_numpy(ep["rgb"][ts][:, v]).permute(0, 3, 1, 2).float() / 255,
                       "K": torch.from_numpy(ep["K"][ts][:, v]), "viewmat": torch.from_numpy(ep["viewmat"][ts][:, v])}
                rgb, depth, alpha = losses.render(g, tgt)
                seg = torch.from_numpy(ep["seg"][ts][:, v])[:, None]
                valid = torch.from_numpy(ep["valid"][ts][:, v])[:, None]
                derr = (depth - torch.from_numpy(ep["depth"][ts][:, v])[:, None]).abs() * 100
                for region, m in (("object", valid & (seg > 0)), ("table", valid & (seg == 0))):
                    a = acc.setdefault((v, own, region), [0.0, 0, 0.0])
                    a[0] += float(derr[m].sum()); a[1] += int(m.sum()); a[2] += float(alpha[m].sum())
for (v, own, region), (s, c, al) in sorted(acc.items()):
    print(f"view {v} {'own Gaussians' if own else 'all Gaussians'} {region}: depth L1 {s / c:.2f} cm, alpha {al / c:.2f}")
