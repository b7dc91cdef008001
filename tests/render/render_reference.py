"""An independent brute-force Gaussian renderer in numpy float64, for the rasteriser tests.

It shares no code with ``bevkit.render``: it projects each Gaussian with its own EWA code
and then runs gsplat's per-pixel loop literally, Gaussian by Gaussian in depth order,
over every pixel at once (the loop body is the per-pixel body of gsplat's CUDA kernel).
"""

from __future__ import annotations

import numpy as np


def quat_to_rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def project_one(mean, cov, model, K, world_to_cam, width, height, eps2d=0.3, near=0.01, far=1e10):
    """One Gaussian: ``(uv [2], conic [3], depth, cov2d [2, 2])``, or None when culled."""
    R, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
    x, y, z = R @ mean + t
    if not (near < z < far):
        return None
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if model == "ortho":
        J = np.array([[fx, 0.0, 0.0], [0.0, fy, 0.0]])
        uv = np.array([fx * x + cx, fy * y + cy])
    else:
        lim_x = (cx / fx + 0.15 * width / fx, (width - cx) / fx + 0.15 * width / fx)
        lim_y = (cy / fy + 0.15 * height / fy, (height - cy) / fy + 0.15 * height / fy)
        tx = z * min(max(x / z, -lim_x[0]), lim_x[1])
        ty = z * min(max(y / z, -lim_y[0]), lim_y[1])
        J = np.array([[fx / z, 0.0, -fx * tx / z**2], [0.0, fy / z, -fy * ty / z**2]])
        uv = np.array([fx * x / z + cx, fy * y / z + cy])
    cov2d = J @ R @ cov @ R.T @ J.T + eps2d * np.eye(2)
    det = cov2d[0, 0] * cov2d[1, 1] - cov2d[0, 1] ** 2
    if det <= 0:
        return None
    rx, ry = np.ceil(3.33 * np.sqrt(cov2d[0, 0])), np.ceil(3.33 * np.sqrt(cov2d[1, 1]))
    if uv[0] + rx <= 0 or uv[0] - rx >= width or uv[1] + ry <= 0 or uv[1] - ry >= height:
        return None
    conic = np.array([cov2d[1, 1], -cov2d[0, 1], cov2d[0, 0]]) / det
    return uv, conic, z, cov2d


def render_reference(
    means,
    covs,
    opacities,
    features,
    model,
    K,
    world_to_cam,
    width,
    height,
    background=None,
    near=0.01,
    far=1e10,
):
    """Render with gsplat's rules; returns ``features [H, W, C]``, ``depth [H, W]``, ``alpha [H, W]``, stats.

    ``stats["stopped"]`` counts pixels where the early stop (T <= 1e-4) fired and
    ``stats["pairs"]`` is the ``[H, W]`` number of Gaussians blended into each pixel.
    """
    means, covs = np.asarray(means, np.float64), np.asarray(covs, np.float64)
    opacities, features = np.asarray(opacities, np.float64), np.asarray(features, np.float64)
    K, world_to_cam = np.asarray(K, np.float64), np.asarray(world_to_cam, np.float64)
    C = features.shape[1]
    visible = []
    for n in range(means.shape[0]):
        if opacities[n] < 1.0 / 255.0:
            continue
        proj = project_one(means[n], covs[n], model, K, world_to_cam, width, height, near=near, far=far)
        if proj is not None:
            visible.append((proj[2], n, proj))
    visible.sort(key=lambda item: (item[0], item[1]))  # front to back, ties by index

    py, px = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    T = np.ones((height, width))
    done = np.zeros((height, width), dtype=bool)
    out = np.zeros((height, width, C))
    depth = np.zeros((height, width))
    pairs = np.zeros((height, width), dtype=np.int64)
    for z, n, (uv, conic, _, _) in visible:
        dx, dy = uv[0] - px, uv[1] - py
        sigma = 0.5 * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy
        alpha = np.minimum(0.999, opacities[n] * np.exp(-sigma))
        active = ~done & (sigma >= 0) & (alpha >= 1.0 / 255.0)
        next_T = T * (1.0 - alpha)
        stop = active & (next_T <= 1e-4)
        done |= stop
        use = active & ~stop
        w = np.where(use, alpha * T, 0.0)
        out += w[..., None] * features[n]
        depth += w * z
        T = np.where(use, next_T, T)
        pairs += use
    if background is not None:
        out += T[..., None] * np.asarray(background, np.float64)
    return out, depth, 1.0 - T, {"stopped": int(done.sum()), "visible": len(visible), "pairs": pairs}


def random_scene(
    n, *, seed, dtype, camera="bev", opacity=(0.05, 0.95), channels=5, spread=30.0, scale=(0.25, 1.0)
):
    """Random Gaussians as torch tensors ``means [n, 3]``, ``quats [n, 4]``, ``scales [n, 3]``,
    ``opacities [n]``, ``features [n, C]``.

    ``camera="bev"``: ego-frame means over ``spread`` metres around the origin, between 1.5 m
    below and 2.5 m above the ground (the BEV camera sits at 3 m). ``camera="pinhole"``: means
    in front of an identity-pose camera, 2 to 10 m deep.
    """
    import torch

    g = torch.Generator().manual_seed(seed)
    if camera == "bev":
        xy = (torch.rand(n, 2, generator=g) - 0.5) * spread
        z = torch.rand(n, 1, generator=g) * 4.0 - 1.5
        means = torch.cat([xy, z], 1)
    else:
        means = torch.cat(
            [(torch.rand(n, 2, generator=g) - 0.5) * 6.0, 2.0 + 8.0 * torch.rand(n, 1, generator=g)], 1
        )
    scales = scale[0] + (scale[1] - scale[0]) * torch.rand(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    opacities = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g)
    features = torch.randn(n, channels, generator=g)
    return [t.to(dtype) for t in (means, quats, scales, opacities, features)]


def covariances_of(quats, scales) -> np.ndarray:
    """``R S S R^T`` per Gaussian, in numpy float64, with this module's own rotation code."""
    q, s = np.asarray(quats, np.float64), np.asarray(scales, np.float64)
    out = np.empty((q.shape[0], 3, 3))
    for n in range(q.shape[0]):
        M = quat_to_rotation(q[n]) * s[n][None, :]
        out[n] = M @ M.T
    return out
