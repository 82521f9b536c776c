"""Probe (lives only in the commit that ran it): what each speed path buys in one `full` training step, interleaved in one run."""
import sys, time
import numpy as np, torch
sys.path.insert(0, "/work/main")
import train, losses, splat, model

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 1)

class _Autograd:  # the tiled renderer's stage with plain autograd instead of _RenderTiles' backward
    @staticmethod
    def apply(g, xs, ys, runs):
        out = g.new_zeros(g.shape[0], ys.shape[1] * xs.shape[1], 5)
        parts = []
        for s, K in runs:
            w, T, ratio = splat._weights(splat._alpha(*splat._footprint(g[s, :K], xs[s], ys[s])))
            parts.append(torch.bmm(w, splat._feats(g[s, :K])))
        return torch.cat(parts) if parts else out

orig_render_tiles, orig_rasterize = splat._RenderTiles, splat.rasterize
orig_forward = model.Policy.forward

def forward_all_rows(self, batch, noise=None, time=None, world_index=None):  # out_rows off: last layer for all
    B = batch["rgb"].shape[0]
    rows = torch.arange(B) if world_index is None else world_index
    prefix = self.encode(batch)
    actions = (batch["actions"] - self.action_mean) / self.action_std
    noise = torch.randn_like(actions) if noise is None else noise
    if time is None:
        a, b = (torch.tensor(x) for x in self.cfg.time_beta)
        time = torch.distributions.Beta(a, b).sample(actions.shape[:1]) * (1 - self.cfg.time_eps) + self.cfg.time_eps
    t = time[:, None, None]
    x_t = t * noise + (1 - t) * actions
    v = self.velocity(prefix, x_t, time)
    world = self.decode_world(prefix, batch, rows) if self.head is not None else None
    return {"v": v, "u": noise - actions, "world": world, "target": prefix.target}

settings = {
    "as shipped": lambda: None,
    "no out_rows": lambda: setattr(model.Policy, "forward", forward_all_rows),
    "autograd tiles": lambda: setattr(splat, "_RenderTiles", _Autograd),
    "dense renderer": lambda: setattr(splat, "rasterize", splat.rasterize_dense),
}
def reset():
    splat._RenderTiles, splat.rasterize, model.Policy.forward = orig_render_tiles, orig_rasterize, orig_forward

cfg = train.TrainConfig()
weights = losses.LossWeights()
demos, runs = train.bench_setup(cfg, ["pi05", "full"], {})
rng = np.random.default_rng(0)
times = {k: [] for k in settings}
times["pi05"] = []
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 15
for i in range(steps + 2):
    for name, apply in settings.items():
        reset(); apply()
        t0 = time.perf_counter()
        train.train_step(*runs["full"], demos, cfg, weights, rng, torch.device("cpu"))
        if i >= 2: times[name].append(time.perf_counter() - t0)
    reset()
    t0 = time.perf_counter()
    train.train_step(*runs["pi05"], demos, cfg, weights, rng, torch.device("cpu"))
    if i >= 2: times["pi05"].append(time.perf_counter() - t0)
base = np.median(times["as shipped"])
print(f"| full step, batch 32, {torch.get_num_threads()} thread(s) | ms (median of {steps}) | ratio to as shipped |")
print("|---|---|---|")
for k, v in times.items():
    print(f"| {k} | {np.median(v)*1e3:.0f} | {np.median(v)/base:.2f} |")
