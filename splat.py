"""Differentiable 3D Gaussian splatting rasterizer in pure PyTorch for a CPU: its definition, then a speed layer.

The definition: the classic 3DGS renderer (Kerbl et al. 2023) with the semantics of gsplat 1.5.3's default
`rasterization` (classic, packed=False, 16x16 tiles, "RGB+ED", no background: black), to be read top to bottom in
`project_gaussians` (steps 1-3) and `rasterize_dense` (4-5, every (pixel, Gaussian) pair with plain autograd):

1. Covariance (3DGS eq. 6).  Sigma = M M^T with M = R(q) diag(s) for unit quaternion q and scales s: positive
   semi-definite by construction.
2. Projection (3DGS eq. 5, EWA).  t = W mu + t_w2c in the camera, pixel (fx t_x / t_z + cx, fy t_y / t_z + cy),
   and Sigma_2d = (J W M)(J W M)^T with J the Jacobian of that map at t, taken with t_x/t_z clamped to
   [-(cx/fx + 0.3 tan_x), (W - cx)/fx + 0.3 tan_x], tan_x = W / (2 fx) (likewise y): Gaussians far beside the view
   get no huge splats.
3. Conic, box, culling (gsplat's fused projection kernel).  0.3 px^2 is added to the diagonal of Sigma_2d; its
   inverse, the conic (a, b, c), gives sigma = 0.5 (a dx^2 + c dy^2) + b dx dy for the offset (dx, dy) of the mean
   from a pixel centre (j+0.5, i+0.5).  Box radii r = ceil(k sqrt(Sigma_2d[x,x])), ceil(k sqrt(Sigma_2d[y,y])),
   k = min(3.33, sqrt(2 ln(255 o))) (`rasterization` hands gsplat's projection the opacities for this).  Culled:
   z outside [0.01, 1e10], det(Sigma_2d) <= 0, o < 1/255, both radii 0, a box off the image (mean + r <= 0 or
   mean - r >= size, per axis).
4. Tiles (3DGS Sec. 6).  A Gaussian is listed in the 16x16 tiles [floor((m - r)/16), ceil((m + r)/16)) per axis,
   each list near to far by the camera z of the mean (ties: index order), and is evaluated at every pixel of every
   tile it is listed in.
5. Compositing (3DGS eq. 3), per pixel along its tile's list: skip if sigma < 0; alpha = min(0.999, o exp(-sigma));
   skip if alpha < 1/255; stop, and draw neither it nor any behind it, once T (1 - alpha) <= 1e-4; else add
   w (rgb, z, 1) with w = alpha T, T *= 1 - alpha.  rgb = sum w rgb + T background, alpha = 1 - T, depth =
   sum w z / max(alpha, 1e-10) (expected depth).  T only falls along the list, so the loop is a threshold on a
   cumulative product.

The speed layer, `rasterize`, which training calls: rasterize_dense's image and gradients (the tests) for a
fraction of the work (`python train.py --bench` times a `full` training step with each); only its computing is
ours.  The box with k = sqrt(2 ln(255 o)) bounds the ellipse o exp(-sigma) = 1/255, so for o <= 1 pixels outside
it are skipped anyway: work goes in 8x8 blocks, each listing the Gaussians whose box reaches it, with the image of
16x16 tiles.  For o > 1 (allowed, as in gsplat; k is capped at 3.33) a block takes its whole tile's list.
(gsplat's pure-PyTorch _torch_impl.py uses k = 3.33 always: other tile lists, the same image for o <= 1, as
sqrt(2 ln 255) < 3.33.)  sigma is computed as a sum of squares, (s dx + t dy)^2 + e dy^2, never < 0, so log alpha
splits into terms per pixel row and column of a block, and alpha as exp(log o - sigma): changes at rounding level.
Blocks, longest list first, go in cache-sized runs, each padded only to its own longest list.  Against a
transcription of gsplat 1.5.3's kernels (the tests; 500 to 3000 Gaussians, 64x64 to 128x128): rgb, depth and alpha
within 1e-10 in float64 and 1e-4 in float32 (the tests' bounds).

Between the two: sh_to_color (degree-1 spherical harmonics) and camera_centers; last, input checks and write_ply.
"""
import functools
import math
import os

import torch
import torch.nn.functional as F

NEAR_PLANE, FAR_PLANE = 0.01, 1e10
BLUR = 0.3            # px^2 added to the 2D covariance diagonal (gsplat's eps2d)
FOV_SLACK = 0.3       # J is clamped to tan(half fov) * 0.3 beyond the image edge
EXTEND = 3.33         # gsplat's largest box half-width, in standard deviations
ALPHA_MIN, ALPHA_MAX = 1.0 / 255.0, 0.999   # 1 - alpha >= 0.001: T never reaches 0
T_MIN = 1e-4
TILE_SIZE = 16        # gsplat's tiles: part of the semantics (step 4)
BLOCK = 8             # compute blocks, BLOCK divides TILE_SIZE: speed only
SH_C0, SH_C1 = 0.28209479177387814, 0.4886025119029199


# 1. Covariance -------------------------------------------------------------------------------------------------------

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


# 2. + 3. Projection, conic, box and culling --------------------------------------------------------------------------

def project_gaussians(means, quats, scales, viewmats, Ks, width, height, opacities=None):
    """Screen-space Gaussians as gsplat's fused projection: mean2d (B,N,2) px, conic (B,N,3) = (a, b, c), depth (B,N)
    camera z, radii (B,N,2) long = box half-widths in x, y (0 if culled) and valid (B,N). Without opacities the box uses
    k = 3.33 and opacity is not culled on. Culled ones get finite stand-ins."""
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
        k = torch.full_like(z, EXTEND)                                 # gsplat without opacities
        if opacities is not None:                                      # o exp(-k^2/2) = 1/255
            valid = valid & (opacities >= ALPHA_MIN)
            k = torch.sqrt(2 * torch.log(opacities.clamp_min(ALPHA_MIN) / ALPHA_MIN))
        radii = torch.ceil(k.clamp_max(EXTEND)[..., None] * torch.sqrt(torch.stack([a, c], -1)))
        size = torch.tensor([width, height], dtype=z.dtype, device=z.device)
        seen = ((mean2d + radii > 0) & (mean2d - radii < size)).all(-1)
        valid = valid & (radii > 0).any(-1) & seen                     # gsplat: radius_clip = 0
        radii = torch.where(valid[..., None], radii, 0.0).long()
    return mean2d, conic, mean_c[..., 2], radii, valid


def _tile_range(mean2d, radii, tile, width, height):
    """Tiles of side `tile` that a box touches, as gsplat's tile intersection: first (inclusive) and end (exclusive)
    tile, x and y, (B,N,2) long each."""
    m, r = mean2d.detach() / tile, radii.to(mean2d.dtype) / tile
    n = torch.tensor([-(-width // tile), -(-height // tile)], device=m.device)
    return (torch.minimum(torch.floor(m - r).clamp_min(0).long(), n),
            torch.minimum(torch.ceil(m + r).clamp_min(0).long(), n))


# The definition: every (pixel, Gaussian) pair ------------------------------------------------------------------------

def _finish(acc, background):
    """acc (B, 5, H, W) = sum w*rgb, sum w*z, sum w  ->  rgb, depth, alpha."""
    rgb, alpha = acc[:, :3], acc[:, 4:5]                               # (B, 3, H, W), (B, 1, H, W)
    if background is not None:
        rgb = rgb + (1 - alpha) * background[:, :, None, None]         # T_final = 1 - sum w
    return rgb, acc[:, 3:4] / alpha.clamp_min(1e-10), alpha


def rasterize_dense(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                    background=None):
    """Reference for `rasterize`: same arguments and result, gsplat's formulas for every (pixel, Gaussian) pair, a pair
    evaluated iff the pixel's 16x16 tile is in the Gaussian's tile range (memory B * N * H * W), plain autograd."""
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, background)
    dev = means.device
    mean2d, conic, depth, radii, valid = project_gaussians(means, quats, scales, viewmats, Ks,
                                                           width, height, opacities)
    t0, t1 = _tile_range(mean2d, radii, TILE_SIZE, width, height)      # (B, N, 2) each
    tx = torch.arange(width, device=dev) // TILE_SIZE                  # (W,) tile column of a pixel
    ty = torch.arange(height, device=dev) // TILE_SIZE                 # (H,)
    in_x = (t0[..., 0, None] <= tx) & (tx < t1[..., 0, None])          # (B, N, W)
    in_y = (t0[..., 1, None] <= ty) & (ty < t1[..., 1, None])          # (B, N, H)
    listed = valid[..., None, None] & in_y[..., :, None] & in_x[..., None, :]   # (B, N, H, W)
    centre = functools.partial(torch.arange, dtype=means.dtype, device=dev)
    dx = mean2d[..., 0, None, None] - (centre(width) + 0.5)            # (B, N, 1, W)
    dy = mean2d[..., 1, None, None] - (centre(height) + 0.5)[:, None]  # (B, N, H, 1)
    a, b, c = (conic[..., i, None, None] for i in range(3))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy            # (B, N, H, W)
    sigma = torch.where(listed & (sigma >= 0), sigma, math.inf)        # inf: alpha 0, no NaN grads
    alpha = (opacities[..., None, None] * torch.exp(-sigma)).clamp_max(ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, 0.0)
    order = torch.sort(torch.where(valid, depth.detach(), math.inf), dim=1, stable=True).indices
    alpha = alpha.gather(1, order[..., None, None].expand_as(alpha))   # near to far along dim 1
    T_after = torch.cumprod(1 - alpha, dim=1)                          # T_{k+1}
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], dim=1)
    w = torch.where(T_after > T_MIN, alpha * T_before, 0.0)            # (B, N, H, W)
    feats = torch.cat([colors, depth[..., None], torch.ones_like(depth[..., None])], -1)
    feats = feats.gather(1, order[..., None].expand_as(feats))         # (B, N, 5)
    return _finish(torch.einsum("bnhw,bnf->bfhw", w, feats), background)


# View-dependent colour ------------------------------------------------------------------------------------------------

def camera_centers(viewmats):
    """World-frame camera centres (B, 3) of world-to-camera matrices (B, 4, 4): -R^T t."""
    _check("viewmats", viewmats, (None, 4, 4))
    return -torch.einsum("bji,bj->bi", viewmats[:, :3, :3], viewmats[:, :3, 3])


def sh_to_color(sh, means, cam_centers):
    """rgb (B,N,3) of degree-1 spherical harmonics sh (B,N,4,3) (per channel: DC, then the three degree-1 coefficients)
    seen from cam_centers (B,3): C0 sh0 + C1 (-y sh1 + z sh2 - x sh3) + 0.5, clamped at 0, with (x, y, z) the unit
    direction from the camera to the mean (the 3DGS / gsplat convention)."""
    _check("sh", sh, (None, None, 4, 3))
    B, N = sh.shape[:2]
    _check("means", means, (B, N, 3), sh)
    _check("cam_centers", cam_centers, (B, 3), sh)
    d = means - cam_centers[:, None, :]                                # (B, N, 3)
    x, y, z = (d * torch.rsqrt((d * d).sum(-1, keepdim=True).clamp_min(1e-24))).split(1, -1)
    rgb = SH_C0 * sh[..., 0, :] + SH_C1 * (-y * sh[..., 1, :] + z * sh[..., 2, :]
                                           - x * sh[..., 3, :])
    return (rgb + 0.5).clamp_min(0.0)


# Speed layer: the tiled renderer that training calls ------------------------------------------------------------------
# 4. Tile binning and depth sort, then 5. per-pixel opacity and compositing over (blocks, pixels, K): with the
# Gaussians innermost, broadcasts and the scans along K run over contiguous memory.

def _prepare(means, quats, scales, opacities, colors, viewmats, Ks, width, height):
    """Rows for the pixel stage, table (B,N,10) = mean2d, s, t, e, log(opacity), rgb, z with sigma = (s dx + t dy)^2 + e
    dy^2: s = sqrt(a/2), t = b / (2 s), e = c/2 - t^2 >= 0 as the conic is positive definite. Also mean2d, radii, valid
    and order (B,N), near to far. Culled Gaussians become null rows."""
    mean2d, conic, depth, radii, valid = project_gaussians(means, quats, scales, viewmats, Ks,
                                                           width, height, opacities)
    a, b, c = conic.unbind(-1)                                         # (B, N) each
    s = torch.sqrt(0.5 * torch.where(valid, a, 1.0))                   # a > 0 when valid
    t = b / (2 * s)
    e = (0.5 * c - t * t).clamp_min(0.0)
    log_o = torch.log(torch.where(valid, opacities, 1.0))              # o >= 1/255 when valid
    table = torch.cat([mean2d, torch.stack([s, t, e, log_o], -1), colors, depth[..., None]], -1)
    table = torch.where(valid[..., None], table, _null_gaussian(table))
    order = torch.sort(torch.where(valid, depth.detach(), math.inf), dim=1, stable=True).indices
    return table, mean2d, radii, valid, order


def _null_gaussian(table):
    """A table row that is never drawn (log opacity -inf)."""
    return torch.cat([table.new_zeros(5), table.new_full((1,), -math.inf), table.new_zeros(4)])


def _bin_blocks(mean2d, radii, valid, order, opacities, width, height):
    """Near-to-far lists per BLOCK x BLOCK block, longest first: idx (Tn, K) of flat indices b*N + n (padding B*N: the
    null row), block ids (Tn,) = (b * blocks_y + block_row) * blocks_x + block_column, list lengths (Tn,). A block lists
    the Gaussians whose 16x16 tile list holds its tile and, for o <= 1, whose box reaches the block (elsewhere alpha <
    1/255: skipped)."""
    B, N = valid.shape
    dev = mean2d.device
    blocks_x, blocks_y = -(-width // BLOCK), -(-height // BLOCK)
    b0, b1 = _tile_range(mean2d, radii, BLOCK, width, height)          # (B, N, 2) each
    t0, t1 = (t * (TILE_SIZE // BLOCK) for t in _tile_range(mean2d, radii, TILE_SIZE, width,
                                                            height))  # in blocks
    wide = (opacities > 1)[..., None]                # k = 3.33 may not hold all alpha >= 1/255
    b0, b1 = torch.where(wide, t0, b0), torch.where(wide, t1, b1)      # t1 may pass the edge
    span = (torch.minimum(b1, b0.new_tensor([blocks_x, blocks_y])) - b0).clamp_min(0)   # (B, N, 2)
    count = torch.where(valid, span[..., 0] * span[..., 1], 0)         # (B, N) blocks per Gaussian
    # Visit the Gaussians image by image, near to far: pairs come out depth-sorted.
    gid = (order + N * torch.arange(B, device=dev)[:, None]).flatten()   # (B*N,)
    cnt = count.flatten()[gid]
    pair_g = torch.repeat_interleave(gid, cnt)                         # (P,) one entry per pair
    local = torch.arange(pair_g.numel(), device=dev) - torch.repeat_interleave(
        torch.cumsum(cnt, 0) - cnt, cnt)                               # (P,) rank in its range
    b0, span = b0.flatten(0, 1)[pair_g], span.flatten(0, 1)[pair_g]    # (P, 2)
    key = ((pair_g // N) * blocks_y + b0[:, 1] + local // span[:, 0]) * blocks_x \
        + b0[:, 0] + local % span[:, 0]                                # (P,) block id
    if B * blocks_x * blocks_y < 2**31:
        key = key.int()                                                # int32 keys sort faster
    key, perm = torch.sort(key, stable=True)                           # stable: keeps depth order
    blocks, lengths = torch.unique_consecutive(key, return_counts=True)   # (Tn,)
    row = torch.repeat_interleave(torch.arange(blocks.numel(), device=dev), lengths)   # (P,)
    slot = torch.arange(key.numel(), device=dev) - (torch.cumsum(lengths, 0) - lengths)[row]
    by_len = torch.argsort(lengths, descending=True, stable=True)
    rank = torch.empty_like(by_len)
    rank[by_len] = torch.arange(by_len.numel(), device=dev)
    K = int(lengths.max()) if lengths.numel() else 0                   # the true longest list
    idx = torch.full((blocks.numel(), K), B * N, dtype=torch.long, device=dev)
    idx[rank[row], slot] = pair_g[perm]
    return idx, blocks[by_len].long(), lengths[by_len]


def _offsets(g, xs, ys):
    """mean2d - pixel centre of rows g (M, K, 10) at columns xs (M, Wt) and rows ys (M, Ht): dx (M, Wt, K), dy (M, Ht,
    K)."""
    return g[:, None, :, 0] - (xs[:, :, None] + 0.5), g[:, None, :, 1] - (ys[:, :, None] + 0.5)


def _footprint(g, xs, ys):
    """log alpha at pixel (row i, column j) = v_i - (ux_j + uy_i)^2 with ux = s dx, uy = t dy, v = log(o) - e dy^2: ux
    (M, Wt, K), uy and v (M, Ht, K)."""
    _, _, s, t, e, log_o = g[..., :6].unbind(-1)                       # (M, K) each
    dx, dy = _offsets(g, xs, ys)
    return s[:, None, :] * dx, t[:, None, :] * dy, log_o[:, None, :] - e[:, None, :] * dy * dy


@functools.lru_cache
def _just_below(x, dtype):
    """The largest `dtype` number below x: F.threshold(y, it, 0) keeps exactly y >= x."""
    return torch.nextafter(torch.tensor(x, dtype=dtype), torch.tensor(0.0, dtype=dtype)).item()


def _alpha(ux, uy, v):
    """alpha (M, Ht*Wt, K) = min(0.999, o exp(-sigma)), exactly 0 where below 1/255."""
    u = ux[:, None, :, :] + uy[:, :, None, :]                          # (M, Ht, Wt, K)
    log_alpha = torch.addcmul(v[:, :, None, :], u, u, value=-1)
    # The floor only touches skipped pairs; exp() that underflows is much slower.
    alpha = torch.exp(log_alpha.clamp_min(-10.0))
    alpha = F.threshold(alpha, _just_below(ALPHA_MIN, u.dtype), 0.0)  # faster than torch.where
    return alpha.clamp(max=ALPHA_MAX).flatten(1, 2)


def _weights(alpha):
    """w_k = alpha_k T_k = T_{k+1} alpha_k / (1 - alpha_k) for alpha (M, P, K), near to far. Zeroing T_{k+1} <= 1e-4
    removes exactly the Gaussian that stops the pixel and all behind it, as T only decreases along k."""
    one_minus = 1 - alpha
    T = F.threshold(torch.cumprod(one_minus, dim=-1), T_MIN, 0.0)      # (M, P, K) T_{k+1}
    return T * (alpha / one_minus)


def _feats(g):
    """What a Gaussian deposits with weight w: rgb, camera z, 1 (for alpha), (M, K, 5)."""
    return torch.cat([g[..., 6:10], torch.ones_like(g[..., :1])], dim=-1)


def _runs(lengths, pixels, budget=1 << 18):
    """Cut the blocks, longest list first, into runs of about `budget` pairs (pixel, Gaussian), each padded only to its
    own longest list: [(slice, K)]."""
    runs, start, lengths = [], 0, lengths.tolist()
    while start < len(lengths):
        stop = min(len(lengths), start + max(1, budget // (lengths[start] * pixels)))
        runs.append((slice(start, stop), lengths[start]))
        start = stop
    return runs


def _composite(g, xs, ys, runs):
    """Packed blocks g (Tn, K, 10) -> (Tn, P, 5) sums of w * (rgb, z, 1), run by run (plain autograd)."""
    if not runs:                                # nothing in view: an empty result that still belongs to the graph
        return g.sum() * g.new_zeros(0, ys.shape[1] * xs.shape[1], 5)
    return torch.cat([torch.bmm(_weights(_alpha(*_footprint(g[s, :K], xs[s], ys[s]))), _feats(g[s, :K]))
                      for s, K in runs])


def rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
              background=None):
    """Render B independent images: rgb (B,3,H,W), depth (B,1,H,W), alpha (B,1,H,W).

    means (B,N,3) world frame; quats (B,N,4) wxyz; scales (B,N,3) and opacities (B,N) activated; colors (B,N,3);
    viewmats (B,4,4) world to camera, OpenCV axes (x right, y down, z forward); Ks (B,3,3) pixel intrinsics (skew
    ignored); background (B,3) or None (black)."""
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                  background)
    B = means.shape[0]
    table, mean2d, radii, valid, order = _prepare(means, quats, scales, opacities, colors,
                                                  viewmats, Ks, width, height)
    idx, blocks, lengths = _bin_blocks(mean2d, radii, valid, order, opacities, width, height)
    flat = torch.cat([table.flatten(0, 1), _null_gaussian(table)[None]])   # (B*N + 1, 10)
    g = flat.index_select(0, idx.flatten()).view(*idx.shape, 10)       # (Tn, K, 10)

    nx, ny = -(-width // BLOCK), -(-height // BLOCK)
    offs = torch.arange(BLOCK, device=means.device)
    xs = (blocks % nx)[:, None] * BLOCK + offs                         # (Tn, BLOCK) pixel columns
    ys = (blocks // nx % ny)[:, None] * BLOCK + offs                   # (Tn, BLOCK) pixel rows
    out = _composite(g, xs, ys, _runs(lengths, BLOCK * BLOCK))         # (Tn, BLOCK^2, 5)

    acc = out.new_zeros(B * ny * nx, BLOCK * BLOCK, 5).index_copy(0, blocks, out)
    acc = acc.view(B, ny, nx, BLOCK, BLOCK, 5).permute(0, 5, 1, 3, 2, 4)
    return _finish(acc.reshape(B, 5, ny * BLOCK, nx * BLOCK)[:, :, :height, :width], background)


# Plumbing: input checks and the field's interchange file --------------------------------------------------------------

def _check(name, x, shape, like=None):
    """Raise ValueError unless x is a finite floating tensor of `shape` (None: any size) with the dtype and device of
    `like`."""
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
                  background):
    for name, v in (("width", width), ("height", height)):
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


PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
                  "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")   # INRIA 3DGS's save_ply at SH degree 0


def write_ply(path, means, quats, scales, opacities, colors):
    """One world's N Gaussians as the INRIA 3DGS binary little-endian .ply that viewers read (SuperSplat, SIBR,
    gsplat's viewer): means (N,3) world frame, quats (N,4) wxyz, scales (N,3) and opacities (N,) activated, colors
    (N,3) in [0,1], stored as degree-0 SH (rgb - 0.5) / C0, opacity as a logit and scales as logs, as 3DGS keeps
    them before activation; normals are zero. Written to a temp file, then renamed."""
    o = opacities.detach().double().clamp(1e-7, 1 - 1e-7)
    cols = [means, torch.zeros_like(means), (colors - 0.5) / SH_C0, torch.log(o / (1 - o))[:, None],
            torch.log(scales), quats]
    data = torch.cat([c.detach().double() for c in cols], 1).float()    # (N, 17) in PLY_PROPERTIES order
    header = "".join(["ply\nformat binary_little_endian 1.0\n", f"element vertex {len(data)}\n",
                      *(f"property float {name}\n" for name in PLY_PROPERTIES), "end_header\n"])
    with open(path + ".tmp", "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.cpu().numpy().astype("<f4").tobytes())
    os.replace(path + ".tmp", path)
