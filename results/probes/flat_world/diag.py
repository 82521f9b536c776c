"""Scratch diagnostics (issue 35 item 1): decode validation frames like evaluate.world_metrics and measure the
head's raw outputs. usage: python logs/diag.py CKPT [ema|model ...] [--metrics] [--eps N]"""
import json
import sys

import numpy as np
import torch

sys.path.insert(0, ".")
import evaluate  # noqa: E402
import model  # noqa: E402
import sim  # noqa: E402

torch.set_num_threads(1)
args = sys.argv[1:]
path = args[0]
do_metrics = "--metrics" in args
eps_n = int(args[args.index("--eps") + 1]) if "--eps" in args else 4
which = [a for a in args[1:] if a in ("ema", "model")] or ["ema"]
ckpt = model.load_checkpoint(path)
for w in which:
    if w not in ckpt:
        continue
    policy = model.Policy.from_checkpoint(ckpt, w).eval()
    if w == "ema":  # as evaluate.py
        pass
    cfg = policy.cfg
    raw = {}
    h1 = policy.head.current.geo_out.register_forward_hook(lambda m, i, o: raw.__setitem__("geo", o))
    h2 = policy.head.d_state.register_forward_hook(lambda m, i, o: raw.__setitem__("field", o))
    h3 = policy.world.register_forward_hook(lambda m, i, o: raw.__setitem__("z", o))
    sd = policy.state_dict()
    pn = {"P_world_state": sd["world.state"].norm(), "P_ray_mlp2": sd["world.ray_mlp.2.weight"].norm(),
          "P_dstate0": sd["head.d_state.0.weight"].norm(), "P_geo_out_w_depth": sd["head.current.geo_out.weight"][0].norm(),
          "P_geo_out_b_depth": sd["head.current.geo_out.bias"][0], "P_geo_out_b_opac": sd["head.current.geo_out.bias"][8],
          "P_geo_out_w_opac": sd["head.current.geo_out.weight"][8].norm()}
    eps = sim.load_demos(sim.collect(4, seed=evaluate.VAL_SEED, out_dir="data/world_val", image_size=cfg.image_size,
                                     camera_jitter=False, verbose=False))[:eps_n]
    s = cfg.image_size // cfg.field_size
    acc = {}

    def add(k, v):
        acc.setdefault(k, []).append(float(v))

    for ep in eps:
        ts = np.arange(0, len(ep["state"]), 4)
        batch = evaluate.obs_to_batch([{**{k: ep[k][t] for k in ("rgb", "state", "K", "viewmat")},
                                        "instruction": ep["instruction"]} for t in ts], "cpu")
        with torch.no_grad():
            prefix = policy.encode(batch)
            world = policy.decode_world(prefix, batch, torch.arange(len(ts)))
        B, V, f = len(ts), cfg.n_views, cfg.field_size
        geo = raw["geo"].unflatten(0, (B, V))  # (B,V,9,f,f)
        d_raw, s_raw, o_raw = geo[:, :, 0], geo[:, :, 1:4], geo[:, :, 8]
        depth = world["depth"]  # (B,V,f,f)
        op = world["opacities"].reshape(B, V, f, f)
        src = lambda x: torch.from_numpy(x[ts][:, :, s // 2::s, s // 2::s])  # noqa: E731
        gt = src(ep["depth"]).float()
        seg = src(ep["seg"])
        valid = src(ep["valid"]).bool()
        obj, tab = valid & (seg > 0), valid & (seg == 0)
        for v in range(V):
            sl = (slice(None), v)
            dv, gv = depth[sl], gt[sl]
            add(f"v{v}_depth_mean", dv.mean())
            add(f"v{v}_gt_mean", gv[valid[sl]].mean())
            # spatial variation within an image: std over the field, averaged over frames
            add(f"v{v}_depth_spatial_std", dv.flatten(1).std(1).mean())
            add(f"v{v}_gt_spatial_std", torch.stack([gv[i][valid[sl][i]].std() for i in range(B)]).mean())
            # temporal variation: std over frames per pixel, mean over pixels
            add(f"v{v}_depth_temporal_std", dv.std(0).mean())
            add(f"v{v}_gt_temporal_std", gv.std(0).mean())
            m_o, m_t = obj[sl], tab[sl]
            if m_o.any():
                add(f"v{v}_objG_depthL1_cm", (dv - gv).abs()[m_o].mean() * 100)
                add(f"v{v}_objG_bias_cm", (dv - gv)[m_o].mean() * 100)
                add(f"v{v}_objG_opacity", op[sl][m_o].mean())
            add(f"v{v}_tabG_depthL1_cm", (dv - gv).abs()[m_t].mean() * 100)
            add(f"v{v}_opacity_mean", op[sl].mean())
            add(f"v{v}_opacity_lt0.1", (op[sl] < 0.1).float().mean())
            add(f"v{v}_opacity_gt0.9", (op[sl] > 0.9).float().mean())
            add(f"v{v}_draw_abs_gt4", (d_raw[sl].abs() > 4).float().mean())
            add(f"v{v}_draw_mean", d_raw[sl].mean())
            add(f"v{v}_sraw_tanh_sat", (torch.tanh(s_raw[sl]).abs() > 0.95).float().mean())
            add(f"v{v}_logscale_over_fp", (cfg.scale_log_range * torch.tanh(s_raw[sl])).mean())
            # per-frame correlation of predicted with GT depth over valid Gaussians
            cs = []
            for i in range(B):
                m = valid[sl][i]
                a, b = dv[i][m], gv[i][m]
                if m.sum() > 3 and a.std() > 1e-6:
                    cs.append(torch.corrcoef(torch.stack([a, b]))[0, 1])
            add(f"v{v}_depth_corr", torch.stack(cs).mean() if cs else float("nan"))
        fut = world.get("future")
        if fut is not None and fut["gate"] is not None:
            add("gate_mean", fut["gate"].mean())
            add("motion_cm_mean", fut["motion"].norm(dim=-1).mean() * 100)
        fld = raw["field"]  # (B*V, C, f, f)
        add("field_abs_mean", fld.abs().mean())
        add("field_frame_std_rel", (fld.unflatten(0, (B, V)).std(0).mean() / fld.abs().mean()))
        add("z_s_norm", raw["z"][:, :cfg.n_state_tokens].norm(dim=-1).mean())
        hs = prefix.h_s  # (B, 16, d)
        add("hS_token_std_over_norm", (hs.std(1).norm(dim=-1) / hs.norm(dim=-1).mean(1)).mean())
        add("hS_frame_std_over_norm", (hs.std(0).norm(dim=-1) / hs.norm(dim=-1).mean(0)).mean())
    h1.remove(); h2.remove(); h3.remove()
    acc.update({k: [float(v)] for k, v in pn.items()})
    out = {"ckpt": path, "weights": w, "step": ckpt.get("step"),
           **{k: round(float(np.nanmean(v)), 4) for k, v in acc.items()}}
    print(json.dumps(out), flush=True)
    if do_metrics:
        rows = evaluate.world_metrics(policy, episodes=4)
        for r in rows:
            print(json.dumps({"ckpt": path, "weights": w, "step": ckpt.get("step"),
                              **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}}), flush=True)
