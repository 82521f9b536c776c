"""The joint objective of GaussianDream++: L = L_act + lambda_cur L_cur + lambda_fut L_fut (eq:joint_objective).

  L_act  flow-matching velocity MSE of the Action Expert (pi0 / pi0.5).
  L_cur  Current World G_t rendered with the cameras of t against the observation at t (eq:current_objective):
         RGB (L1 + D-SSIM), metric depth and alpha on valid pixels only, and a scale regulariser.
  L_fut  every Future World G_{t+h} rendered with the cameras of t+h against the observation at t+h, plus the 3D
         flow of each Gaussian against the exact flow of its source pixel and static consistency (eq:future_objective).

A pixel without a surface (valid = False) is excluded from depth and alpha: missing depth is never read as
"far" or "transparent". Every weight lives in LossWeights; a weight of 0 switches its term off (the
supervision ablations) and skips computing that term (the render itself still runs while any image term is on).
The current and future images of a step go through one splat.rasterize call; nothing here knows about MuJoCo.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.profiler import record_function

import splat


@dataclass
class LossWeights:
    cur: float = 1.0       # lambda_cur, the Current World objective
    fut: float = 1.0       # lambda_fut, the Future World objective
    rgb: float = 1.0       # lambda_rgb, L1 + D-SSIM photometric term (current and future)
    ssim: float = 0.2      # share of (1 - SSIM) inside L_rgb, as in 3DGS
    depth: float = 1.0     # lambda_depth, L1 metric depth in metres on valid pixels (current and future)
    alpha: float = 0.5     # lambda_alpha, coverage: valid pixels must be opaque (current only, as in the paper)
    reg: float = 0.1       # lambda_reg, penalty on Gaussian scales above reg_scale (keeps splats local)
    reg_scale: float = 0.05  # metres
    flow: float = 10.0     # lambda_flow, L1 in metres between m * delta_mu and the exact 3D flow (flows are cm)
    stat: float = 10.0     # lambda_stat, |m * delta_mu| on pixels whose body did not move (gated futures only)


def gaussian_window(size=11, sigma=1.5):
    """The 1D Gaussian (size,) summing to 1; the 2D window is its outer product, so a blur is two 1D passes."""
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim(x, y, size=11, sigma=1.5, reduce=True):
    """Structural similarity of images x, y (B,C,H,W) in [0,1] with an 11x11 Gaussian window, zero-padded as in
    3DGS's ssim; the mean over pixels, or the per-pixel map (B,C,H,W) with reduce=False."""
    stats = torch.cat([x, y, x * x, y * y, x * y], 1)                   # (B, 5C, H, W): one blur for all five
    g = gaussian_window(size, sigma).to(x)
    k = stats.shape[1]
    stats = F.conv2d(stats, g.view(1, 1, size, 1).expand(k, 1, size, 1), padding=(size // 2, 0), groups=k)
    stats = F.conv2d(stats, g.view(1, 1, 1, size).expand(k, 1, 1, size), padding=(0, size // 2), groups=k)
    mu_x, mu_y, xx, yy, xy = stats.chunk(5, 1)                           # (B, C, H, W) each
    var_x, var_y, cov = xx - mu_x ** 2, yy - mu_y ** 2, xy - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return s.mean() if reduce else s


def masked_mean(x, mask):
    """Mean of x over mask (broadcast); exactly 0 when the mask is empty (nothing to supervise)."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


GAUSS = ("means", "quats", "scales", "opacities", "sh")
IMAGE = ("rgb", "depth", "valid", "K", "viewmat")


def render(gauss, K, viewmat, size):
    """Render M images of Gaussians gauss[k] (M,N,...) with cameras K (M,3,3), viewmat (M,4,4) (eq:current_render)."""
    with record_function("rasterizer"):
        colors = splat.sh_to_color(gauss["sh"], gauss["means"], splat.camera_centers(viewmat))  # (M, N, 3)
        return splat.rasterize(gauss["means"], gauss["quats"], gauss["scales"], gauss["opacities"], colors,
                               viewmat, K, size, size)


def image_terms(jobs, w):
    """The RGB (L1 + D-SSIM), depth and alpha terms of every job, rendered in one rasterizer call: at these
    sizes a call costs about the same for 1 image as for 4, the time goes into per-operation overhead.

    jobs: {prefix: (gauss, tgt, alpha_term)}, gauss (M,N,...) one Gaussian set per image; tgt "rgb" (M,3,S,S) in
    [0,1], "depth" (M,1,S,S) metres, "valid" (M,1,S,S) bool, "K" (M,3,3) at render size S, "viewmat" (M,4,4).
    Returns {f"{prefix}_{term}": value} and {prefix: (rgb, depth, alpha)}.
    """
    if not jobs or not (w.rgb or w.depth or w.alpha):
        return {}, {}
    gauss = {k: torch.cat([g[k] for g, _, _ in jobs.values()]) for k in GAUSS}
    tgt = {k: torch.cat([t[k] for _, t, _ in jobs.values()]) for k in IMAGE}
    images = render(gauss, tgt["K"], tgt["viewmat"], tgt["rgb"].shape[-1])
    for name, img in zip(("rgb", "depth", "alpha"), images):
        if not torch.isfinite(img).all():
            raise FloatingPointError(f"the renderer produced a non-finite {name} image ({', '.join(jobs)})")
    rgb, depth, alpha = images
    l1 = (rgb - tgt["rgb"]).abs()                                        # (M, 3, S, S)
    d_ssim = 1 - ssim(rgb, tgt["rgb"], reduce=False) if w.rgb and w.ssim else None  # (M, 3, S, S)
    terms, out, start = {}, {}, 0
    for prefix, (_, t, alpha_term) in jobs.items():
        i = slice(start, start + len(t["rgb"]))
        start = i.stop
        out[prefix] = (rgb[i], depth[i], alpha[i])
        if w.rgb:
            terms[f"{prefix}_rgb"] = l1[i].mean() if d_ssim is None else \
                (1 - w.ssim) * l1[i].mean() + w.ssim * d_ssim[i].mean()
        if w.depth:
            terms[f"{prefix}_depth"] = masked_mean((depth[i] - t["depth"]).abs(), t["valid"])
        if w.alpha and alpha_term:
            terms[f"{prefix}_alpha"] = masked_mean(1 - alpha[i], t["valid"])
    return terms, out


def repeat_views(gauss, V):
    """World Gaussians (B,N,...) -> one copy per view (B*V,N,...): both views see the same shared world."""
    return {k: gauss[k].repeat_interleave(V, 0) for k in GAUSS}


def current_views(world, tgt):
    """The images of L_cur (eq:current_objective): the Current World of the samples tgt["index"] (R,), once per
    target view; tgt images are (R*V, ...) sample-major. Returns (gauss, tgt) for image_terms."""
    idx, V = tgt["index"], tgt["K"].shape[0] // len(tgt["index"])
    return repeat_views({k: world[k][idx] for k in GAUSS}, V), tgt


def future_views(world, tgt):
    """The images of L_fut (eq:future_objective): the Future World of each rendered sample tgt["index"] (R,) and
    horizon slot tgt["slot"] (Hr,) whose t+h lies inside the episode (tgt["horizon_valid"] (R,Hr)), once per view,
    seen with the cameras of t+h; tgt images are (R*Hr*V, ...) in (sample, slot, view) order. Returns (gauss, tgt)
    for image_terms, or None when no horizon is valid."""
    idx, slot, fut = tgt["index"], tgt["slot"], world["future"]
    V = tgt["K"].shape[0] // (len(idx) * len(slot))
    pairs = tgt["horizon_valid"].flatten()                               # (R*Hr,) invalid horizons: no target
    if not pairs.any():
        return None
    gauss = {k: fut[k][idx][:, slot].flatten(0, 1)[pairs] for k in GAUSS}
    keep = pairs.repeat_interleave(V)                                    # (R*Hr*V,)
    return repeat_views(gauss, V), {k: tgt[k][keep] for k in IMAGE}


def motion_terms(world, tgt, w):
    """L_flow and L_stat of L_fut (eq:future_objective) for residual futures: m * delta_mu of every Gaussian
    against the exact 3D flow of its source pixel, "flow" (R,Hr,N,3), where "flow_valid" (R,Hr,N); and |m delta_mu|
    where "static" says nothing moved. L_stat is static consistency, so it comes with the motion gate: a future
    without a gate (`coupled`, m = 1) has L_flow only."""
    fut, terms = world["future"], {}
    motion = fut["motion"][tgt["index"]][:, tgt["slot"]]                 # (R, Hr, N, 3) m * delta_mu
    ok = tgt["flow_valid"] & tgt["horizon_valid"][..., None]
    if w.flow:
        terms["fut_flow"] = masked_mean((motion - tgt["flow"]).abs().sum(-1), ok)
    if w.stat and fut["gate"] is not None:
        terms["fut_stat"] = masked_mean(motion.abs().sum(-1), ok & tgt["static"])
    return terms


def action_loss(out):
    """L_act: flow-matching velocity MSE, every action dimension is real (no padding to a wider action)."""
    return F.mse_loss(out["v"], out["u"])


def total_loss(out, targets, w):
    """eq:joint_objective. out: the policy's forward dict; targets: {"cur": ..., "fut": ...} or missing parts.
    Returns the scalar loss, a dict of float terms for the log and the rendered images (for figures)."""
    loss = action_loss(out)
    terms, jobs, images = {"act": loss.detach()}, {}, {}
    world = out.get("world")
    cur = world is not None and bool(w.cur) and "cur" in targets
    fut = world is not None and world.get("future") is not None and bool(w.fut) and "fut" in targets
    if cur:
        jobs["cur"] = (*current_views(world, targets["cur"]), True)
    if fut and (views := future_views(world, targets["fut"])) is not None:
        jobs["fut"] = (*views, False)                                    # no alpha term: eq:future_objective
    world_terms, images = image_terms(jobs, w)
    if cur and w.reg:
        world_terms["cur_reg"] = F.relu(world["scales"] - w.reg_scale).mean() / w.reg_scale
    if fut and world["future"].get("delta") is not None:                 # residual futures (coupled, full)
        world_terms.update(motion_terms(world, targets["fut"], w))
    # w_h is uniform: every rendered (sample, horizon) image counts the same in the means of image_terms
    lam = {"cur": w.cur, "fut": w.fut}
    for name, value in world_terms.items():
        prefix, term = name.split("_")
        loss = loss + lam[prefix] * getattr(w, term) * value
    terms.update(world_terms)
    if not torch.isfinite(loss):
        bad = [k for k, v in terms.items() if not math.isfinite(float(v.detach()))]
        raise FloatingPointError(f"non-finite loss; non-finite terms: {bad or 'the sum'}")
    return loss, {k: float(v.detach()) for k, v in terms.items()}, images
