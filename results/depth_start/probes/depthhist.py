"""Probe: per view, the decoded depth's quantiles and the share of Gaussians under 0.2 m, on validation frames."""
import sys, torch, numpy as np
sys.path.insert(0, '.')
import evaluate, model, sim
policy = model.Policy.from_checkpoint(model.load_checkpoint(sys.argv[1])).eval()
ep = sim.load_demos(sim.collect(1, seed=evaluate.VAL_SEED, out_dir="data/world_val", image_size=64,
                                camera_jitter=False, verbose=False))[0]
ts = np.arange(0, len(ep["state"]), 4)
batch = evaluate.obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                                "instruction": ep["instruction"]} for t in ts], "cpu")
with torch.no_grad():
    w = policy.decode_world(policy.encode(batch), batch, torch.arange(len(ts)))
for v in range(2):
    d = w["depth"][:, v].flatten()
    o = w["opacities"].unflatten(1, (2, -1))[:, v].flatten()
    print(v, "depth q05/50/95", [round(float(x), 3) for x in d.quantile(torch.tensor([.05, .5, .95]))],
          "share<0.2m", round(float((d < 0.2).float().mean()), 3), "their opacity", round(float(o[d < 0.2].mean()), 3) if (d<0.2).any() else None,
          "rows<0.2m", sorted(set((torch.nonzero(w["depth"][0, v] < 0.2)[:, 0]).tolist())))
