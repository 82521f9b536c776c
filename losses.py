"""The joint objective of GaussianDream++: L = L_act + lambda_cur L_cur + lambda_fut L_fut (eq:joint_objective).

  L_act  flow-matching velocity MSE of the Action Expert (pi0 / pi0.5).
  L_cur  Current World G_t rendered with the cameras of t against the observation at t (eq:current_objective):
         RGB (L1 + D-SSIM), metric depth and alpha on valid pixels only, and a scale regulariser.
  L_fut  every Future World G_{t+h} rendered with the cameras of t+h against the observation at t+h, plus the 3D
         flow of each Gaussian against the exact flow of its source pixel and static consistency (eq:future_objective).

A pixel without a surface (valid = False) is excluded from depth and alpha: missing depth is never read as
"far" or "transparent". Every weight lives in LossWeights; a weight of 0 switches its term off (the
supervision ablations) and skips computing that term (the render itself still runs while any image term is on).
The renderer is splat.rasterize; nothing here knows about MuJoCo.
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
    stat: float = 10.0     # lambda_stat, |m * delta_mu| on pixels whose body did not move


def gaussian_window(size=11, sigma=1.5):
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    g = g / g.sum()
    return g[:, None] * g[None, :]                                       # (size, size), sums to 1


def ssim(x, y, size=11, sigma=1.5, reduce=True):
    """Structural similarity of images x, y (B,C,H,W) in [0,1] with an 11x11 Gaussian window, zero-padded as in
    3DGS's ssim; the mean over pixels, or the per-pixel map (B,C,H,W) with reduce=False."""
    C = x.shape[1]
    w = gaussian_window(size, sigma).to(x)[None, None].expand(C, 1, size, size)
    blur = lambda img: F.conv2d(img, w, padding=size // 2, groups=C)   # noqa: E731
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x ** 2
    var_y = blur(y * y) - mu_y ** 2
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return s.mean() if reduce else s


def masked_mean(x, mask):
    """Mean of x over mask (broadcast); exactly 0 when the mask is empty (nothing to supervise)."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def rgb_loss(pred, target, w):
    l1 = (pred - target).abs().mean()
    return l1 if w.ssim == 0 else (1 - w.ssim) * l1 + w.ssim * (1 - ssim(pred, target))


def render(gauss, K, viewmat, size):
    """Render M images of Gaussians gauss[k] (M,N,...) with cameras K (M,3,3), viewmat (M,4,4) (eq:current_render)."""
    with record_function("rasterizer"):
        colors = splat.sh_to_color(gauss["sh"], gauss["means"], splat.camera_centers(viewmat))  # (M, N, 3)
        return splat.rasterize(gauss["means"], gauss["quats"], gauss["scales"], gauss["opacities"], colors,
                               viewmat, K, size, size)


def render_terms(gauss, tgt, w, prefix, alpha_term=True):
    """Render Gaussians (M,N,...) into M target images; return the RGB / depth (/ alpha) terms that are on.

    tgt: "rgb" (M,3,S,S) in [0,1], "depth" (M,1,S,S) metres, "valid" (M,1,S,S) bool, "K" (M,3,3) at render
    size S, "viewmat" (M,4,4).
    """
    S = tgt["rgb"].shape[-1]
    rgb, depth, alpha = render(gauss, tgt["K"], tgt["viewmat"], S)
    for name, img in (("rgb", rgb), ("depth", depth), ("alpha", alpha)):
        if not torch.isfinite(img).all():
            raise FloatingPointError(f"the renderer produced a non-finite {name} image ({prefix})")
    terms = {}
    if w.rgb:
        terms[f"{prefix}_rgb"] = rgb_loss(rgb, tgt["rgb"], w)
    if w.depth:
        terms[f"{prefix}_depth"] = masked_mean((depth - tgt["depth"]).abs(), tgt["valid"])
    if w.alpha and alpha_term:
        terms[f"{prefix}_alpha"] = masked_mean(1 - alpha, tgt["valid"])
    return terms, (rgb, depth, alpha)


def repeat_views(gauss, V):
    """World Gaussians (B,N,...) -> one copy per view (B*V,N,...): both views see the same shared world."""
    return {k: gauss[k].repeat_interleave(V, 0) for k in ("means", "quats", "scales", "opacities", "sh")}


def current_loss(world, tgt, w):
    """L_cur (eq:current_objective). tgt as in render_terms with M = B*V (sample-major), plus "index" (B,) that
    says which samples of the batch are rendered (a subset keeps the step cheap)."""
    idx, V = tgt["index"], tgt["K"].shape[0] // len(tgt["index"])
    gauss = repeat_views({k: world[k][idx] for k in ("means", "quats", "scales", "opacities", "sh")}, V)
    terms, images = render_terms(gauss, tgt, w, "cur")
    if w.reg:
        terms["cur_reg"] = F.relu(world["scales"] - w.reg_scale).mean() / w.reg_scale
    weights = {"rgb": w.rgb, "depth": w.depth, "alpha": w.alpha, "reg": w.reg}
    return sum(weights[k.split("_")[1]] * v for k, v in terms.items()), terms, images


def future_loss(world, tgt, w):
    """L_fut (eq:future_objective), over the rendered samples tgt["index"] (R,) and horizon slots tgt["slot"]
    (Hr,). tgt images are (R*Hr*V, ...) in (sample, slot, view) order, with the cameras of t+h; "horizon_valid"
    (R,Hr) marks t+h inside the episode (only those are rendered); "flow" (R,Hr,N,3) is the exact flow of each
    Gaussian's source pixel, "flow_valid" and "static" (R,Hr,N) say where it is defined and where nothing moved."""
    idx, slot, fut = tgt["index"], tgt["slot"], world["future"]
    R, Hr = len(idx), len(slot)
    V = tgt["K"].shape[0] // (R * Hr)
    terms, images = {}, None
    pairs = tgt["horizon_valid"].flatten()                               # (R*Hr,) invalid horizons: no target
    if pairs.any():
        gauss = {k: fut[k][idx][:, slot].flatten(0, 1)[pairs] for k in ("means", "quats", "scales", "opacities", "sh")}
        keep = pairs.repeat_interleave(V)                                # (R*Hr*V,)
        img_tgt = {k: tgt[k][keep] for k in ("rgb", "depth", "valid", "K", "viewmat")}
        terms, images = render_terms(repeat_views(gauss, V), img_tgt, w, "fut", alpha_term=False)
    if fut.get("delta") is not None:                                     # residual futures (coupled, full)
        motion = (fut["gate"][..., None] * fut["delta"])[idx][:, slot]  # (R, Hr, N, 3) m * delta_mu
        ok = tgt["flow_valid"] & tgt["horizon_valid"][..., None]
        if w.flow:
            terms["fut_flow"] = masked_mean((motion - tgt["flow"]).abs().sum(-1), ok)
        if w.stat:
            terms["fut_stat"] = masked_mean(motion.abs().sum(-1), ok & tgt["static"])
    weights = {"rgb": w.rgb, "depth": w.depth, "flow": w.flow, "stat": w.stat}  # no alpha: eq:future_objective
    # w_h is uniform: every rendered (sample, horizon) image counts the same in the means above
    loss = sum(weights[k.split("_")[1]] * v for k, v in terms.items())
    return loss, terms, images


def action_loss(out):
    """L_act: flow-matching velocity MSE, every action dimension is real (no padding to a wider action)."""
    return F.mse_loss(out["v"], out["u"])


def total_loss(out, targets, w):
    """eq:joint_objective. out: the policy's forward dict; targets: {"cur": ..., "fut": ...} or missing parts.
    Returns the scalar loss, a dict of float terms for the log and the rendered images (for figures)."""
    loss = action_loss(out)
    terms, images = {"act": loss.detach()}, {}
    world = out.get("world")
    if world is not None and w.cur and "cur" in targets:
        l_cur, t, images["cur"] = current_loss(world, targets["cur"], w)
        loss, terms = loss + w.cur * l_cur, {**terms, **t}
    if world is not None and world.get("future") is not None and w.fut and "fut" in targets:
        l_fut, t, images["fut"] = future_loss(world, targets["fut"], w)
        if t:
            loss, terms = loss + w.fut * l_fut, {**terms, **t}
    if not torch.isfinite(loss):
        bad = [k for k, v in terms.items() if not math.isfinite(float(v.detach()))]
        raise FloatingPointError(f"non-finite loss; non-finite terms: {bad or 'the sum'}")
    return loss, {k: float(v.detach()) for k, v in terms.items()}, images
