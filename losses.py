"""The joint objective of GaussianDream++, L = L_act + lambda_cur L_cur + lambda_fut L_fut: Eq. 16 (eq:joint_objective;
equations are numbered as the paper's PDF prints them).

  L_act  flow-matching velocity MSE of the Action Expert (pi0 / pi0.5).
  L_cur  (Eq. 10, eq:current_objective) the Current World G_t rendered with the cameras of t against the observation
         at t: RGB (L1 + D-SSIM), metric depth and alpha on valid pixels, and a scale regulariser. Metric depth is
         supervised twice: the rendered depth, and the depth map bar D_t that H_geo predicts for every view
         (Eq. 6, eq:gaussian_attributes), at each Gaussian's pixel.
  L_fut  each Future World G_{t+h} rendered with the cameras of t+h against the observation at t+h (RGB, depth), the 3D
         motion of each Gaussian against the exact flow of its source pixel (L_flow) and, for gated futures, static
         consistency (L_stat), both squared errors in dm^2 (Eq. 15, eq:future_objective). scene_flow computes the exact
         flow they compare with, from the demos' depth, segmentation and every body's pose.
  L_target  with ModelConfig.target_readout only (not in the paper): the named object's and plate's world
         positions read out of the words' states, squared error in decimetres, a grounding auxiliary.

A pixel without a surface (valid = False) is excluded from depth and alpha: missing depth is never read as "far"
or "transparent". Every term is computed and logged; its weight in LossWeights decides what it adds to the
gradient (0 switches it off, the supervision ablations). Nothing here knows about MuJoCo.
"""
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

import model
import splat


@dataclass
class LossWeights:
    cur: float = 0.1       # lambda_cur, weight of L_cur (chosen on validation seeds: results/README.md)
    fut: float = 0.1       # lambda_fut, weight of the Future World objective L_fut (as lambda_cur)
    rgb: float = 1.0       # lambda_rgb, L1 + D-SSIM photometric term (current and future)
    ssim: float = 0.2      # share of (1 - SSIM) inside L_rgb, as in 3DGS
    depth: float = 1.0     # lambda_depth, L1 metric depth in metres on valid pixels (current, bar D_t, future)
    alpha: float = 0.5     # lambda_alpha, coverage: valid pixels must be opaque (current only, as in the paper)
    reg: float = 0.1       # lambda_reg, penalty on Gaussian scales above reg_scale (keeps splats local)
    reg_scale: float = 0.05  # metres, the scale above which lambda_reg penalises
    flow: float = 10.0     # lambda_flow, squared error in dm^2 between m * delta_mu and the exact 3D flow
    stat: float = 10.0     # lambda_stat, |m * delta_mu|^2 in dm^2 on pixels whose body did not move (gated only)
    target: float = 1.0    # grounding auxiliary (not in the paper), with ModelConfig.target_readout only

    def __post_init__(self):
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"lambda_{name} must be a finite number >= 0, got {value}")
        if self.ssim > 1 or self.reg_scale == 0:
            raise ValueError(f"lambda_ssim must be in 0..1 and lambda_reg_scale > 0, got {self.ssim}, {self.reg_scale}")


GAUSS = ("means", "quats", "scales", "opacities", "sh")
FLOW_UNIT = 0.1  # metres: motion errors are squared in decimetres, so L_flow starts near L_act's size


def motion_error(motion, flow):
    """|motion - flow|^2 in dm^2 per Gaussian, (...,3) -> (...). Squared, not L1: a Gaussian that the head cannot
    yet tell apart from static ones then predicts its mean motion, where L1's optimum, the median, is exactly 0
    whenever fewer than half of such Gaussians move (results/README.md, "A future that moves")."""
    return ((motion - flow) / FLOW_UNIT).pow(2).sum(-1)


def gaussian_window(size=11, sigma=1.5):
    """The 1D Gaussian (size,) summing to 1; the 2D window is its outer product, so a blur is two 1D passes."""
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-x ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def ssim(x, y, size=11, sigma=1.5):
    """Mean structural similarity of images x, y (B,C,H,W) in [0,1], 11x11 Gaussian window zero-padded (3DGS)."""
    stats = torch.cat([x, y, x * x, y * y, x * y], 1)                   # (B, 5C, H, W): one blur for all five
    g = gaussian_window(size, sigma).to(x)
    k = stats.shape[1]
    stats = F.conv2d(stats, g.view(1, 1, size, 1).expand(k, 1, size, 1), padding=(size // 2, 0), groups=k)
    stats = F.conv2d(stats, g.view(1, 1, 1, size).expand(k, 1, 1, size), padding=(0, size // 2), groups=k)
    mu_x, mu_y, xx, yy, xy = stats.chunk(5, 1)                           # (B, C, H, W) each
    var_x, var_y, cov = xx - mu_x ** 2, yy - mu_y ** 2, xy - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return s.mean()


def masked_mean(x, mask):
    """Mean of x over mask (broadcast); exactly 0 when the mask is empty (nothing to supervise)."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def render(gauss, tgt, rasterize=splat.rasterize):
    """Render M images of Gaussians gauss[k] (M,N,...) with the target cameras tgt["K"] (M,3,3) at the target's
    size and tgt["viewmat"] (M,4,4) (Eq. 9, eq:current_render; Eq. 14, eq:future_render): rgb, depth, alpha (M,C,S,S).
    rasterize: splat.rasterize, or splat.rasterize_dense (its reference, which --bench times)."""
    size = tgt["rgb"].shape[-1]
    colors = splat.sh_to_color(gauss["sh"], gauss["means"], splat.camera_centers(tgt["viewmat"]))  # (M, N, 3)
    images = rasterize(gauss["means"], gauss["quats"], gauss["scales"], gauss["opacities"], colors, tgt["viewmat"],
                       tgt["K"], size, size)
    for name, img in zip(("rgb", "depth", "alpha"), images):
        if not torch.isfinite(img).all():
            raise FloatingPointError(f"the renderer produced a non-finite {name} image")
    return images


def per_view(gauss, V):
    """World Gaussians (B,N,...) -> one copy per view (B*V,N,...): every view sees the same shared world."""
    return {k: gauss[k].repeat_interleave(V, 0) for k in GAUSS}


def photometric(rgb, target, w):
    """L_rgb: (1 - ssim) L1 + ssim (1 - SSIM), as in 3DGS. rgb, target (M,3,S,S) in [0,1]."""
    return (1 - w.ssim) * (rgb - target).abs().mean() + w.ssim * (1 - ssim(rgb, target))


def current_loss(gaussians, tgt, w, rasterize=splat.rasterize):
    """L_cur = lambda_rgb L_rgb + lambda_depth L_depth + lambda_alpha L_alpha + lambda_reg L_reg
    (Eq. 10, eq:current_objective). gaussians: the Current World of R samples (R,N,...); tgt: their images seen from V
    views, (R*V, ...) sample-major: "rgb" (R*V,3,S,S), "depth" and "valid" (R*V,1,S,S), "K" at size S, "viewmat", and
    for every view (rendered or not) the depth and validity at each Gaussian's pixel, "gauss_depth" and
    "gauss_valid" (R,V_all,f,f). Returns the loss, its terms and the rendered images."""
    V = len(tgt["K"]) // len(gaussians["means"])
    rgb, depth, alpha = render(per_view(gaussians, V), tgt, rasterize)
    # Depth twice: the render, and bar D_t (Eq. 6, eq:gaussian_attributes) of every view, so that each view's own
    # Gaussians are placed even where the other view's already draw its pixels.
    terms = {"rgb": photometric(rgb, tgt["rgb"], w),
             "depth": masked_mean((depth - tgt["depth"]).abs(), tgt["valid"]),
             "depth_map": masked_mean((gaussians["depth"] - tgt["gauss_depth"]).abs(), tgt["gauss_valid"]),
             "alpha": masked_mean(1 - alpha, tgt["valid"]),
             "reg": F.relu(gaussians["scales"] - w.reg_scale).mean() / w.reg_scale}  # this code's form: no paper one
    loss = w.rgb * terms["rgb"] + w.depth * (terms["depth"] + terms["depth_map"]) + w.alpha * terms["alpha"] \
        + w.reg * terms["reg"]
    return loss, terms, (rgb, depth, alpha)


def future_loss(future, tgt, w, rasterize=splat.rasterize):
    """L_fut (Eq. 15, eq:future_objective) = lambda_rgb L_rgb + lambda_depth L_depth over the Future Worlds G_{t+h} seen
    with the cameras of t+h, + lambda_flow L_flow + lambda_stat L_stat for residual futures. future: the head's futures
    of R samples at the horizon slots tgt["slot"] (Hr,), each (R,Hn,N,...); tgt images (R*Hr*V, ...) in (sample,
    slot, view) order, "horizon_valid" (R,Hr) where t+h lies inside the episode, per-Gaussian "flow" (R,Hr,N,3),
    "flow_valid" and "static" (R,Hr,N). The weight w_h is uniform: every rendered image counts the same."""
    R, slot, ok = len(future["means"]), tgt["slot"], tgt["horizon_valid"]  # ok (R, Hr)
    V = len(tgt["K"]) // (R * len(slot))
    loss, terms, images = future["means"].new_zeros(()), {}, None
    if ok.any():                                                         # horizons past the episode: no target
        gauss = {k: future[k][:, slot][ok] for k in GAUSS}               # (n_ok, N, ...)
        seen = {k: tgt[k][ok.flatten().repeat_interleave(V)] for k in ("rgb", "depth", "valid", "K", "viewmat")}
        rgb, depth, alpha = images = render(per_view(gauss, V), seen, rasterize)
        terms["rgb"] = photometric(rgb, seen["rgb"], w)
        terms["depth"] = masked_mean((depth - seen["depth"]).abs(), seen["valid"])
        loss = w.rgb * terms["rgb"] + w.depth * terms["depth"]
    # Residual futures only (coupled, full): `uncoupled` regenerates its Gaussians per horizon, so no primitive
    # persists from t to t+h and no motion exists to compare with the flow; its future has RGB and depth alone.
    if future["motion"] is not None:
        motion = future["motion"][:, slot]                               # (R, Hr, N, 3) m * delta_mu
        supervised = tgt["flow_valid"] & ok[..., None]                   # (R, Hr, N) valid, on a body, in the episode
        terms["flow"] = masked_mean(motion_error(motion, tgt["flow"]), supervised)  # L_flow
        loss = loss + w.flow * terms["flow"]
        if future["gate"] is not None:                                   # static consistency needs the gate m
            # The flow here is exact, zero on static pixels, so L_flow already asks them for no motion: L_stat
            # re-weights those pixels (the paper adds it for noisy estimated flow) rather than adding information.
            terms["stat"] = masked_mean(motion_error(motion, 0), supervised & tgt["static"])  # L_stat
            loss = loss + w.stat * terms["stat"]
    return loss, terms, images


def action_loss(out):
    """L_act: flow-matching velocity MSE; every action dimension is real (no padding to a wider action)."""
    return F.mse_loss(out["v"], out["u"])


def target_loss(out, positions):
    """L_target (not in the paper): squared error of the read-out positions out["readout"] of the named object and
    plate against their true positions (B, 2, 3), in decimetres, so that the term starts near 1 like L_act."""
    return ((out["readout"] - positions) * 10).pow(2).mean()


def total_loss(out, targets, w, rasterize=splat.rasterize):
    """L = L_act + lambda_cur L_cur + lambda_fut L_fut (Eq. 16, eq:joint_objective). out: the policy's forward dict;
    targets: {"cur": ..., "fut": ...} for the samples the head decoded ({} without a head), and "positions"
    (B, 2, 3) the named object's and plate's world positions when the policy reads them out (target_readout).
    Returns the loss and a dict of float terms for the log ("act", "cur_rgb", ..., "fut_flow", ...)."""
    loss = action_loss(out)
    log = {"act": loss}
    if out.get("readout") is not None:
        log["target"] = target_loss(out, targets["positions"])
        loss = loss + w.target * log["target"]
    gaussians = out["gaussians"]
    if gaussians is not None and "cur" in targets:
        l_cur, terms, _ = current_loss(gaussians, targets["cur"], w, rasterize)
        loss = loss + w.cur * l_cur
        log.update({f"cur_{k}": v for k, v in terms.items()})
    if gaussians is not None and gaussians.get("future") is not None and "fut" in targets:
        l_fut, terms, _ = future_loss(gaussians["future"], targets["fut"], w, rasterize)
        loss = loss + w.fut * l_fut
        log.update({f"fut_{k}": v for k, v in terms.items()})
    log = {k: float(v.detach()) for k, v in log.items()}
    if not torch.isfinite(loss):
        bad = [k for k, v in log.items() if not math.isfinite(v)]
        raise FloatingPointError(f"non-finite loss; non-finite terms: {bad or 'the sum'}")
    return loss, log


# ------------------------------------------------------------------ L_flow's target: the exact scene flow
def scene_flow(depth, K, viewmat, seg, valid, poses_t, poses_th, image_size, static_tol=1e-3):
    """The exact 3D flow from t to t+h of each field cell's pixel, L_flow's target (Eq. 15, eq:future_objective), and a
    static mask. depth, seg (body id, -1 none), valid (B,V,h,w) at the cells' pixels (model.at_gaussians) of
    images image_size wide (the field's stride is image_size / h, as in model.camera_rays); K (B,V,3,3), viewmat
    (B,V,4,4) at t; poses_t, poses_th (B,nbody,7) every body's world position and quaternion (wxyz) at t and t+h.
    Each valid pixel is unprojected at t (model.unproject) and moved rigidly with its body's pose change, in
    float64. Returns flow (B,V,h,w,3) float32 metres, 0 where invalid or on no body, and static (B,V,h,w) bool:
    the supervised pixels (valid, on a body) whose point moved less than static_tol metres."""
    X = model.unproject(depth.double(), K.double(), viewmat.double(), image_size)  # (B, V, h, w, 3)
    b, body = torch.arange(len(seg), device=seg.device)[:, None, None, None], seg.long().clamp_min(0)
    (o_t, R_t), (o_th, R_th) = ((p[..., :3][b, body], splat.quat_to_rotmat(p[..., 3:])[b, body])  # one R per body,
                                for p in (poses_t.double(), poses_th.double()))  # then each pixel's (B,V,h,w,3[,3])
    local = ((X - o_t)[..., None, :] @ R_t)[..., 0, :]                   # R_t^T (X - o_t): in the body's frame
    moved = (R_th @ local[..., None])[..., 0] + o_th                     # the same material point at t+h
    ok = valid & (seg >= 0)
    flow = torch.where(ok[..., None], moved - X, 0.0).float()
    return flow, ok & (flow.norm(dim=-1) < static_tol)


def gaussian_flow(arrays, t, th, s):
    """scene_flow at every pixel-aligned Gaussian (field stride s) from steps t to th, (n,) indices, of a demo's
    numpy arrays (sim.collect): tensors flow (n,V,h,w,3) metres, static and supervised (valid, on a body) (n,V,h,w)."""
    depth, seg, valid = (torch.from_numpy(model.at_gaussians(arrays[k][t], s)) for k in ("depth", "seg", "valid"))
    K, viewmat, p_t, p_th = (torch.from_numpy(x) for x in (arrays["K"][t], arrays["viewmat"][t], arrays["poses"][t],
                                                           arrays["poses"][th]))
    flow, static = scene_flow(depth, K, viewmat, seg, valid, p_t, p_th, arrays["depth"].shape[-1])
    return flow, static, valid & (seg >= 0)
