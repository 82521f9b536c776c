"""Differentiable 3D Gaussian splatting rasterizer in pure PyTorch.

The classic 3DGS renderer (Kerbl et al. 2023, "3D Gaussian Splatting for
Real-Time Radiance Field Rendering") with the conventions of gsplat's default
mode, written for a CPU and to be read top to bottom:

1. Covariance (paper eq. 6).  A Gaussian has mean mu, unit quaternion q and
   scales s.  Sigma = M M^T with M = R(q) diag(s) is positive semi-definite
   by construction, whatever the optimiser does to q and s.
2. Projection (paper eq. 5, EWA splatting).  The mean goes to the camera,
   t = W mu + t_w2c, and to pixels, (fx t_x / t_z + cx, fy t_y / t_z + cy).
   That map is not linear, so the 2D covariance uses its Jacobian J at t:
   Sigma_2d = J W Sigma W^T J^T = (J W M)(J W M)^T.  Like gsplat, J is taken
   with t_x/t_z and t_y/t_z clamped to 30% beyond the image edge, so that
   Gaussians far beside the view do not get huge, meaningless splats.
3. Conic and radius.  0.3 px^2 is added to the diagonal of Sigma_2d (a
   low-pass filter: every splat covers about a pixel); its inverse, the conic
   (a, b, c), gives power = 0.5 (a dx^2 + c dy^2) + b dx dy for the offset
   (dx, dy) of the projected mean from a pixel centre.  A Gaussian reaches
   the pixels whose centres lie in the square of half-width
   r = ceil(3 sqrt(largest eigenvalue)) around its mean.  Gaussians nearer
   than 0.01 (or behind the camera), degenerate, or off the image are culled.
4. Tiles and depth order (paper Sec. 6).  The image is cut into 8x8 tiles.
   Each (image, tile, Gaussian) overlap is a pair; sorting the pairs by
   (image, tile, depth) gives every tile its near-to-far list, packed into a
   padded (tiles, K) index tensor, K the true longest list: nothing is ever
   dropped.  Padding points at a null Gaussian that is never drawn.
5. Compositing (paper eq. 3).  alpha = min(0.999, o exp(-power)); pairs with
   alpha < 1/255 are skipped.  With T_k = prod_{j<k} (1 - alpha_j) a pixel
   gets C = sum_k w_k c_k + T_final * background, w_k = alpha_k T_k.  It stops
   at the first Gaussian that would bring T to 1e-4 or below and draws
   neither that one nor any behind it.  T only decreases along the list, so
   the rule is a threshold on a cumulative product, and the paper's loop
   becomes a few whole-tensor operations on (tiles, pixels, K) tensors.
   Depth is the w-weighted mean of camera z; alpha = sum_k w_k = 1 - T_final.

Speed.  Written as a sum of squares, power = (s dx + t dy)^2 + e dy^2, log
alpha splits into terms per pixel row and column of a tile, and about ten
cheap passes over the (tiles, pixels, K) tensors remain.  Tiles, longest list
first, go in cache-sized runs, each padded only to its own longest list, and
that stage has a hand-written backward (_RenderTiles): autograd would store a
dozen tensors of that size.  The dense reference runs the same functions under
plain autograd and checks it.

Deviations from gsplat, on purpose.  gsplat lets a Gaussian reach every pixel
of every 16x16 tile its square touches, so its images depend a little on the
tile size; here it reaches exactly the pixels inside its square, and the
result does not depend on tile_size.  The sum of squares is >= 0 also after
rounding, so gsplat's "skip if power < 0" never fires, and alpha is taken as
exp(log o - power): both change results at the level of rounding only.

Also here: sh_to_color (degree-1 spherical harmonics) and camera_centers.
rasterize_dense, the all-pairs reference, serves the tests and the benchmark,
`python splat.py --bench`.
"""
import argparse
import functools
import math
import time

import torch
import torch.nn.functional as F

NEAR_PLANE, FAR_PLANE = 0.01, 1e10
BLUR = 0.3            # px^2 added to the 2D covariance diagonal (low-pass filter)
FOV_SLACK = 0.3       # J is clamped to tan(half fov) * 0.3 beyond the image edge
ALPHA_MIN, ALPHA_MAX = 1.0 / 255.0, 0.999   # 1 - alpha >= 0.001: T never reaches 0
LOG_ALPHA_MAX = math.log(ALPHA_MAX) - 1e-6  # exp() of anything below stays below ALPHA_MAX
T_MIN = 1e-4
OFF = 1e15            # added to ux outside a Gaussian's square: OFF^2 still fits in float32
TILE_SIZE = 8
SH_C0, SH_C1 = 0.28209479177387814, 0.4886025119029199


def _check(name, x, shape, like=None):
    """Raise ValueError unless x is a finite floating tensor of `shape` (None: any
    size) with the dtype and device of `like`."""
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise ValueError(f"{name} must be a floating point tensor")
    if x.dim() != len(shape) or any(s not in (None, d) for s, d in zip(shape, x.shape)):
        want = ", ".join("?" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} must have shape ({want}), got {tuple(x.shape)}")
    if like is not None and (x.dtype, x.device) != (like.dtype, like.device):
        raise ValueError(f"{name} must have the dtype and device of the other inputs")
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains non-finite values")


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                  background, tile_size=TILE_SIZE):
    for name, v in (("width", width), ("height", height), ("tile_size", tile_size)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    _check("means", means, (None, None, 3))
    B, N = means.shape[:2]
    for name, x, shape in (("quats", quats, (B, N, 4)), ("scales", scales, (B, N, 3)),
                           ("opacities", opacities, (B, N)), ("colors", colors, (B, N, 3)),
                           ("viewmats", viewmats, (B, 4, 4)), ("Ks", Ks, (B, 3, 3))):
        _check(name, x, shape, means)
    if background is not None:
        _check("background", background, (B, 3), means)
    if not ((Ks[:, 0, 0] > 0) & (Ks[:, 1, 1] > 0)).all():
        raise ValueError("Ks must have positive focal lengths fx = K[0,0], fy = K[1,1]")


# 1. Covariance -----------------------------------------------------------------

def quat_to_rotmat(quats):
    """Rotation matrices (..., 3, 3) of quaternions (..., 4), wxyz, normalised here."""
    q = quats * torch.rsqrt((quats * quats).sum(-1, keepdim=True).clamp_min(1e-24))
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).unflatten(-1, (3, 3))


def covariance_factor(quats, scales):
    """M = R S (..., 3, 3), the square root of Sigma = M M^T = R S S^T R^T."""
    return quat_to_rotmat(quats) * scales[..., None, :]                # scales the columns of R


# 2. + 3. Projection, conic and radius --------------------------------------------

def project_gaussians(means, quats, scales, viewmats, Ks, width, height):
    """Screen-space Gaussians: mean2d (B,N,2) px, conic (B,N,3) = (a, b, c),
    depth (B,N) camera z, box (B,N,4) long = first/last pixel column and row
    inside the 3-sigma square, valid (B,N).  Culled ones get finite stand-ins."""
    W = viewmats[:, :3, :3]                                            # (B, 3, 3) world to camera
    mean_c = torch.einsum("bij,bnj->bni", W, means) + viewmats[:, None, :3, 3]   # (B, N, 3)
    WM = torch.einsum("bij,bnjk->bnik", W, covariance_factor(quats, scales))    # (B, N, 3, 3)
    x, y, z = mean_c.unbind(-1)                                        # (B, N) each
    valid = (z >= NEAR_PLANE) & (z <= FAR_PLANE)
    z = torch.where(valid, z, 1.0)                                     # safe divisor, zero gradient

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]                      # (B, 1)
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    u = torch.maximum(torch.minimum(x / z, (width - cx) / fx + FOV_SLACK * tan_x),
                      -(cx / fx + FOV_SLACK * tan_x))                  # clamped x/z, (B, N)
    v = torch.maximum(torch.minimum(y / z, (height - cy) / fy + FOV_SLACK * tan_y),
                      -(cy / fy + FOV_SLACK * tan_y))
    # J = [[fx/z, 0, -fx u/z], [0, fy/z, -fy v/z]]; the rows of J W M:
    r0 = (fx / z)[..., None] * (WM[..., 0, :] - u[..., None] * WM[..., 2, :])   # (B, N, 3)
    r1 = (fy / z)[..., None] * (WM[..., 1, :] - v[..., None] * WM[..., 2, :])   # (B, N, 3)
    a, b, c = (r0 * r0).sum(-1) + BLUR, (r0 * r1).sum(-1), (r1 * r1).sum(-1) + BLUR
    det = a * c - b * b
    valid = valid & (det > 0)
    det = torch.where(valid, det, 1.0)
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)          # (B, N, 3) Sigma_2d^-1
    mean2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)   # (B, N, 2)

    with torch.no_grad():                                              # piecewise constant
        mid = 0.5 * (a + c)
        radius = torch.ceil(3 * torch.sqrt(mid + torch.sqrt((mid * mid - det).clamp_min(0.01))))
        size = torch.tensor([width, height], dtype=z.dtype, device=z.device)
        lo = torch.ceil(mean2d - radius[..., None] - 0.5)              # |pixel centre - mean| <= r
        hi = torch.floor(mean2d + radius[..., None] - 0.5)
        first = torch.minimum(lo.clamp_min(0), size).long()            # (B, N, 2) x, y
        last = torch.minimum(hi.clamp_min(-1), size - 1).long()
        valid = valid & (first <= last).all(-1)                        # off the image: culled
        box = torch.stack([first[..., 0], last[..., 0], first[..., 1], last[..., 1]], dim=-1)
    return mean2d, conic, mean_c[..., 2], box, valid


def _prepare(means, quats, scales, opacities, colors, viewmats, Ks, width, height):
    """Rows for the pixel stage, table (B,N,10) = mean2d, s, t, e, log(opacity),
    rgb, z with power = (s dx + t dy)^2 + e dy^2: s = sqrt(a/2), t = b / (2 s),
    e = c/2 - t^2 >= 0 as the conic is positive definite.  Also box, valid and
    order (B,N), near to far.  Culled Gaussians become null rows."""
    mean2d, conic, depth, box, valid = project_gaussians(means, quats, scales, viewmats, Ks,
                                                         width, height)
    a, b, c = conic.unbind(-1)                                         # (B, N) each
    s = torch.sqrt(0.5 * torch.where(valid, a, 1.0))                   # a > 0 when valid
    t = b / (2 * s)
    e = (0.5 * c - t * t).clamp_min(0.0)
    live = valid & (opacities > 0)
    log_o = torch.log(torch.where(live, opacities, 1.0))               # safe: no inf gradient
    table = torch.cat([mean2d, torch.stack([s, t, e, log_o], -1), colors, depth[..., None]], -1)
    table = torch.where(live[..., None], table, _null_gaussian(table))
    order = torch.sort(torch.where(valid, depth.detach(), math.inf), dim=1, stable=True).indices
    return table, box, valid, order


def _null_gaussian(table):
    """A table row that is never drawn (log opacity -inf)."""
    return torch.cat([table.new_zeros(5), table.new_full((1,), -math.inf), table.new_zeros(4)])


# 4. Tile binning and depth sort --------------------------------------------------

def _bin_tiles(box, valid, order, width, height, tile):
    """Near-to-far lists per tile, longest first: idx (Tn, K) of flat indices
    b*N + n (padding B*N: the null row), tile ids (Tn,) = (b * tiles_y +
    tile_row) * tiles_x + tile_column, and list lengths (Tn,)."""
    B, N = valid.shape
    dev = box.device
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    t0, t1 = box[..., 0::2] // tile, box[..., 1::2] // tile            # (B, N, 2) tile x, y
    span = t1 - t0 + 1                                                 # (B, N, 2)
    count = torch.where(valid, span[..., 0] * span[..., 1], 0)         # (B, N) tiles per Gaussian
    # Visit the Gaussians image by image, near to far: pairs come out depth-sorted.
    gid = (order + N * torch.arange(B, device=dev)[:, None]).flatten()   # (B*N,)
    cnt = count.flatten()[gid]
    pair_g = torch.repeat_interleave(gid, cnt)                         # (P,) one entry per pair
    local = torch.arange(pair_g.numel(), device=dev) - torch.repeat_interleave(
        torch.cumsum(cnt, 0) - cnt, cnt)                               # (P,) tile number in its box
    t0, span = t0.flatten(0, 1)[pair_g], span.flatten(0, 1)[pair_g]    # (P, 2)
    key = ((pair_g // N) * tiles_y + t0[:, 1] + local // span[:, 0]) * tiles_x \
        + t0[:, 0] + local % span[:, 0]                                # (P,) tile id
    if B * tiles_x * tiles_y < 2**31:
        key = key.int()                                                # sorts about 2x faster
    key, perm = torch.sort(key, stable=True)                           # stable: keeps depth order
    tiles, lengths = torch.unique_consecutive(key, return_counts=True)   # (Tn,)
    row = torch.repeat_interleave(torch.arange(tiles.numel(), device=dev), lengths)   # (P,)
    slot = torch.arange(key.numel(), device=dev) - (torch.cumsum(lengths, 0) - lengths)[row]
    by_len = torch.argsort(lengths, descending=True, stable=True)
    rank = torch.empty_like(by_len)
    rank[by_len] = torch.arange(by_len.numel(), device=dev)
    K = int(lengths.max()) if lengths.numel() else 0                   # the true longest list
    idx = torch.full((tiles.numel(), K), B * N, dtype=torch.long, device=dev)
    idx[rank[row], slot] = pair_g[perm]
    return idx, tiles[by_len].long(), lengths[by_len]


# 5. Per-pixel opacity and front-to-back compositing ------------------------------
# Layout (tiles, pixels, K): with the Gaussians innermost, broadcasts and the
# scans along K run over contiguous memory.

def _offsets(g, xs, ys):
    """mean2d - pixel centre of rows g (M, K, 10) at columns xs (M|1, Wt) and
    rows ys (M|1, Ht): dx (M, Wt, K), dy (M, Ht, K)."""
    return g[:, None, :, 0] - (xs[:, :, None] + 0.5), g[:, None, :, 1] - (ys[:, :, None] + 0.5)


def _footprint(g, box, xs, ys):
    """log alpha at pixel (row i, column j) = v_i - (ux_j + uy_i)^2 with ux = s dx,
    uy = t dy, v = log(o) - e dy^2.  Outside a Gaussian's square, OFF is added
    to ux and OFF^2 subtracted from v: alpha is 0 and gradients stay finite.
    Returns ux (M, Wt, K), uy and v (M, Ht, K)."""
    _, _, s, t, e, log_o = g[..., :6].unbind(-1)                       # (M, K) each
    dx, dy = _offsets(g, xs, ys)
    col, row = xs[:, :, None], ys[:, :, None]                          # (M|1, Wt, 1), (M|1, Ht, 1)
    off_col = (col < box[:, None, :, 0]) | (col > box[:, None, :, 1])   # (M, Wt, K)
    off_row = (row < box[:, None, :, 2]) | (row > box[:, None, :, 3])   # (M, Ht, K)
    ux = s[:, None, :] * dx + OFF * off_col                            # cheaper than torch.where
    v = log_o[:, None, :] - e[:, None, :] * dy * dy - OFF * OFF * off_row
    return ux, t[:, None, :] * dy, v


@functools.lru_cache
def _just_below(x, dtype):
    """The largest `dtype` number below x: F.threshold(y, it, 0) keeps exactly y >= x."""
    return torch.nextafter(torch.tensor(x, dtype=dtype), torch.tensor(0.0, dtype=dtype)).item()


def _alpha(ux, uy, v):
    """alpha (M, Ht*Wt, K) = min(0.999, o exp(-power)), exactly 0 where below 1/255."""
    u = ux[:, None, :, :] + uy[:, :, None, :]                          # (M, Ht, Wt, K)
    log_alpha = torch.addcmul(v[:, :, None, :], u, u, value=-1)
    # The floor only touches skipped pairs; exp() that underflows is ten times slower.
    alpha = torch.exp(log_alpha.clamp_min(-10.0))
    alpha = F.threshold(alpha, _just_below(ALPHA_MIN, u.dtype), 0.0)  # 6x faster than torch.where
    return alpha.clamp(max=ALPHA_MAX).flatten(1, 2)


def _weights(alpha):
    """w_k = alpha_k T_k = T_{k+1} alpha_k / (1 - alpha_k) for alpha (M, P, K), near to far.

    Zeroing T_{k+1} <= 1e-4 removes exactly the Gaussian that stops the pixel
    and all behind it, as T only decreases along k.  Returns w, T_{k+1}, ratio.
    """
    one_minus = 1 - alpha
    T = F.threshold(torch.cumprod(one_minus, dim=-1), T_MIN, 0.0)      # (M, P, K)
    ratio = alpha / one_minus
    return T * ratio, T, ratio


def _feats(g):
    """What a Gaussian deposits with weight w: rgb, camera z, 1 (for alpha), (M, K, 5)."""
    return torch.cat([g[..., 6:10], torch.ones_like(g[..., :1])], dim=-1)


def _runs(lengths, pixels, budget=1 << 18):
    """Cut the tiles, longest list first, into runs of about `budget` pairs
    (pixel, Gaussian), each padded only to its own longest list: [(slice, K)]."""
    runs, start, lengths = [], 0, lengths.tolist()
    while start < len(lengths):
        stop = min(len(lengths), start + max(1, budget // (lengths[start] * pixels)))
        runs.append((slice(start, stop), lengths[start]))
        start = stop
    return runs


class _RenderTiles(torch.autograd.Function):
    """Packed tiles g (Tn, K, 10) -> (Tn, P, 5) sums of w * (rgb, z, 1), run by run.
    Saves T and ratio, two (r, P, K) tensors per run, for a hand-written backward."""

    @staticmethod
    def forward(ctx, g, box, xs, ys, runs):
        out = g.new_zeros(g.shape[0], ys.shape[1] * xs.shape[1], 5)
        ctx.saved, ctx.runs = [], runs
        for s, K in runs:
            alpha = _alpha(*_footprint(g[s, :K], box[s, :K], xs[s], ys[s]))   # (r, P, K)
            w, T, ratio = _weights(alpha)
            out[s] = torch.bmm(w, _feats(g[s, :K]))
            ctx.saved.append((T, ratio))
        ctx.save_for_backward(g, box, xs, ys)
        return out

    @staticmethod
    def backward(ctx, grad_out):                                       # (Tn, P, 5)
        g, box, xs, ys = ctx.saved_tensors
        grad = torch.zeros_like(g)
        for (s, K), (T, ratio) in zip(ctx.runs, ctx.saved):
            gs, go = g[s, :K], grad_out[s]                             # (r, K, 10), (r, P, 5)
            w = T * ratio                                              # (r, P, K)
            grad[s, :K, 6:10] = torch.bmm(w.transpose(1, 2), go)[..., :4]   # rgb, z
            gw = torch.bmm(go, _feats(gs).transpose(1, 2))             # (r, P, K) dL/dw_k
            csum = torch.cumsum(w * gw, dim=-1)
            minus_behind = csum - csum[..., -1:]                       # -sum_{j>k} w_j dL/dw_j
            # alpha_k enters w_k = alpha_k T_k and, as (1 - alpha_k), each w_j behind it:
            # q_k = alpha_k dL/dalpha_k = dL/dlog_alpha_k = ratio_k (T_{k+1} dL/dw_k - behind_k)
            q = ratio * torch.addcmul(minus_behind, T, gw)
            if gs[..., 5].max() >= LOG_ALPHA_MAX:                      # some alpha may be clamped
                alpha = _alpha(*_footprint(gs, box[s, :K], xs[s], ys[s]))
                q = torch.where(alpha < ALPHA_MAX, q, 0.0)             # min(0.999, .) is flat there
            q = q.unflatten(1, (ys.shape[1], xs.shape[1]))             # (r, Ht, Wt, K)
            _, _, s_, t, e, _ = gs[..., :6].unbind(-1)                 # (r, K) each
            dx, dy = _offsets(gs, xs[s], ys[s])                        # (r, Wt, K), (r, Ht, K)
            uq = ((s_[:, None] * dx)[:, None] + (t[:, None] * dy)[:, :, None]).mul_(q)
            g_ux, g_uy, g_v = -2 * uq.sum(1), -2 * uq.sum(2), q.sum(2)  # log_alpha = v - u^2
            g_vdy = g_v * dy                                           # ux = s dx, uy = t dy,
            grad[s, :K, :6] = torch.stack([                            # v = log(o) - e dy^2
                s_ * g_ux.sum(1), t * g_uy.sum(1) - 2 * e * g_vdy.sum(1),   # mx, my
                (g_ux * dx).sum(1), (g_uy * dy).sum(1), -(g_vdy * dy).sum(1),   # s, t, e
                g_v.sum(1)], dim=-1)                                   # log(o)
        return grad, None, None, None, None


def _finish(acc, background):
    """acc (B, 5, H, W) = sum w*rgb, sum w*z, sum w  ->  rgb, depth, alpha."""
    rgb, alpha = acc[:, :3], acc[:, 4:5]                               # (B, 3, H, W), (B, 1, H, W)
    if background is not None:
        rgb = rgb + (1 - alpha) * background[:, :, None, None]         # T_final = 1 - sum w
    return rgb, acc[:, 3:4] / alpha.clamp_min(1e-10), alpha


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
              background=None, *, tile_size=TILE_SIZE):
    """Render B independent images: rgb (B,3,H,W), depth (B,1,H,W), alpha (B,1,H,W).

    means (B,N,3) world frame; quats (B,N,4) wxyz; scales (B,N,3) and
    opacities (B,N) activated; colors (B,N,3); viewmats (B,4,4) world to
    camera, OpenCV axes (x right, y down, z forward); Ks (B,3,3) pixel
    intrinsics (skew ignored); background (B,3) or None (black).
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                  background, tile_size)
    B, ts = means.shape[0], tile_size
    table, box, valid, order = _prepare(means, quats, scales, opacities, colors, viewmats, Ks,
                                        width, height)
    idx, tiles, lengths = _bin_tiles(box, valid, order, width, height, ts)   # (Tn, K), (Tn,) x 2
    flat = torch.cat([table.flatten(0, 1), _null_gaussian(table)[None]])   # (B*N + 1, 10)
    g = flat.index_select(0, idx.flatten()).view(*idx.shape, 10)       # (Tn, K, 10)
    g_box = torch.cat([box.flatten(0, 1), box.new_zeros(1, 4)])[idx]   # (Tn, K, 4)

    tiles_x, tiles_y = -(-width // ts), -(-height // ts)
    offs = torch.arange(ts, device=means.device)
    xs = (tiles % tiles_x)[:, None] * ts + offs                        # (Tn, ts) pixel columns
    ys = (tiles // tiles_x % tiles_y)[:, None] * ts + offs             # (Tn, ts) pixel rows
    out = _RenderTiles.apply(g, g_box, xs, ys, _runs(lengths, ts * ts))   # (Tn, ts*ts, 5)

    acc = out.new_zeros(B * tiles_y * tiles_x, ts * ts, 5).index_copy(0, tiles, out)
    acc = acc.view(B, tiles_y, tiles_x, ts, ts, 5).permute(0, 5, 1, 3, 2, 4)
    return _finish(acc.reshape(B, 5, tiles_y * ts, tiles_x * ts)[:, :, :height, :width], background)


def rasterize_dense(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                    background=None):
    """Reference for `rasterize`: same arguments and result, every Gaussian at
    every pixel (memory B * N * H * W), plain autograd."""
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, background)
    B = means.shape[0]
    table, box, valid, order = _prepare(means, quats, scales, opacities, colors, viewmats, Ks,
                                        width, height)
    g = torch.gather(table, 1, order[..., None].expand(-1, -1, 10))    # (B, N, 10) near to far
    g_box = torch.gather(box, 1, order[..., None].expand(-1, -1, 4))   # (B, N, 4)
    xs = torch.arange(width, device=means.device)[None]                # (1, W)
    ys = torch.arange(height, device=means.device)[None]               # (1, H)
    w = _weights(_alpha(*_footprint(g, g_box, xs, ys)))[0]             # (B, H*W, N)
    acc = torch.bmm(w, _feats(g))                                      # (B, H*W, 5)
    return _finish(acc.view(B, height, width, 5).permute(0, 3, 1, 2), background)


# View-dependent colour -------------------------------------------------------------

def camera_centers(viewmats):
    """World-frame camera centres (B, 3) of world-to-camera matrices (B, 4, 4): -R^T t."""
    _check("viewmats", viewmats, (None, 4, 4))
    return -torch.einsum("bji,bj->bi", viewmats[:, :3, :3], viewmats[:, :3, 3])


def sh_to_color(sh, means, cam_centers):
    """rgb (B,N,3) of degree-1 spherical harmonics sh (B,N,4,3) (per channel: DC,
    then the three degree-1 coefficients) seen from cam_centers (B,3):
    C0 sh0 + C1 (-y sh1 + z sh2 - x sh3) + 0.5, clamped at 0, with (x, y, z) the
    unit direction from the camera to the mean (the 3DGS / gsplat convention)."""
    _check("sh", sh, (None, None, 4, 3))
    B, N = sh.shape[:2]
    _check("means", means, (B, N, 3), sh)
    _check("cam_centers", cam_centers, (B, 3), sh)
    d = means - cam_centers[:, None, :]                                # (B, N, 3)
    x, y, z = (d * torch.rsqrt((d * d).sum(-1, keepdim=True).clamp_min(1e-24))).split(1, -1)
    rgb = SH_C0 * sh[..., 0, :] + SH_C1 * (-y * sh[..., 1, :] + z * sh[..., 2, :]
                                           - x * sh[..., 3, :])
    return (rgb + 0.5).clamp_min(0.0)


# Benchmark -------------------------------------------------------------------------

def bench_scene(batch, n, size, seed=0):
    """n Gaussians of 1-3 cm at 0.5-1 m depth, spread a little wider than a 60 degree view."""
    gen = torch.Generator().manual_seed(seed)
    rand = functools.partial(torch.rand, generator=gen)
    z = 0.5 + 0.5 * rand(batch, n, 1)
    f = 0.5 * size / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    return dict(means=torch.cat([(2 * rand(batch, n, 2) - 1) * 0.6 * z, z], -1),
                quats=torch.randn(batch, n, 4, generator=gen),
                scales=0.01 + 0.02 * rand(batch, n, 3),
                opacities=0.1 + 0.8 * rand(batch, n), colors=rand(batch, n, 3),
                viewmats=torch.eye(4).repeat(batch, 1, 1), Ks=K.repeat(batch, 1, 1),
                width=size, height=size)


def _bench():
    torch.set_num_threads(2)
    print(f"{'renderer':>8} {'B x N':>9} {'size':>7} {'fwd ms':>8} {'fwd+bwd ms':>11}")
    for size in (64, 128):
        scene = bench_scene(8, 2048, size)
        for name in ("means", "quats", "scales", "opacities", "colors"):
            scene[name].requires_grad_(True)

        def run(render, backward, images):
            for s in images:                                           # dense: one by one (memory)
                with torch.set_grad_enabled(backward):
                    out = render(**{k: v[s] if torch.is_tensor(v) else v for k, v in scene.items()})
                if backward:
                    sum(o.sum() for o in out).backward()

        def best_ms(fn, reps):                                         # min: the machine is shared
            times = []
            for _ in range(reps + (reps > 1)):                         # + a warm-up run
                start = time.perf_counter()
                fn()
                times.append(time.perf_counter() - start)
            return 1e3 * min(times[-reps:])

        ms = {}
        for label, render, images, reps in (
                ("tiled", rasterize, [slice(None)], 5),
                ("dense", rasterize_dense, [slice(i, i + 1) for i in range(8)], 1)):
            ms[label] = [best_ms(lambda: run(render, bwd, images), reps) for bwd in (False, True)]
            print(f"{label:>8} {'8 x 2048':>9} {f'{size}x{size}':>7} {ms[label][0]:8.1f} "
                  f"{ms[label][1]:11.1f}")
        print(f"{'speed-up':>8} {'':>9} {'':>7} {ms['dense'][0] / ms['tiled'][0]:7.1f}x "
              f"{ms['dense'][1] / ms['tiled'][1]:10.1f}x")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Gaussian splatting rasterizer.")
    parser.add_argument("--bench", action="store_true",
                        help="time the tiled renderer against the dense reference")
    if parser.parse_args().bench:
        _bench()
    else:
        parser.print_help()
