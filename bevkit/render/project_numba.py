"""Compiled CPU projection of 3D Gaussians (numba), forward and backward: gsplat's fused projection.

The rules are :func:`bevkit.render.projection.project_gaussians`' (gsplat 1.5.3's
``fully_fused_projection``), for one camera, in one pass per Gaussian: the covariance from
``(quats, scales)`` or given, the camera-frame mean and covariance, the 2D mean and covariance
(EWA with gsplat's Jacobian clamp for pinhole, linear for ortho), ``eps2d``, the conic, the
``3.33``-sigma box and the culling. The backward is written out by hand (the chain rule of the
same expressions, as gsplat's ``fully_fused_projection_bwd`` does) and runs per Gaussian too.

Why it exists: the torch projection is dozens of small tensor ops forward and as many again
backward; on the 40k BEV scene they took 43 ms forward plus backward on one core (a busy
machine), where these kernels take 2.2 ms forward and 2.8 ms backward at 2 threads
(``docs/rasteriser.md``). It computes in float64 whatever the
input dtype and stores in the input's dtype, so in float32 it is slightly more precise than the
torch projection, which it equals to float32 rounding; in float64 it equals it to 1e-12.

Gradients flow only through the visible Gaussians: the renderer never reads the others'
outputs, so their gradients are zero there and here alike.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .cameras import OrthoCamera, PinholeCamera
from .numba_runtime import as_numpy, kernel_call, prefaulted
from .projection import ALPHA_MIN, RADIUS_SIGMAS

try:
    from numba import njit, prange
except ImportError:  # pragma: no cover - the api only calls this module when numba is usable
    njit = None

__all__ = ["numba_project"]

# F.normalize's eps: a quaternion shorter than this is divided by it (a zero one is the identity).
_QUAT_EPS = 1e-12
_RADIUS_MAX = 2.0**30


if njit is not None:

    @njit(cache=True)
    def _sym(s, i, j):
        """Entry ``(i, j)`` of a symmetric 3x3 stored as ``(00, 01, 02, 11, 12, 22)``."""
        if i > j:
            i, j = j, i
        return s[3 * i - i * (i + 1) // 2 + j]

    @njit(cache=True)
    def _conjugate(rot, s, transpose):
        """``R s R^T`` (``R^T s R`` when ``transpose``) of a symmetric 6-tuple ``s``, as a 6-tuple."""
        a00, a01, a02, a11, a12, a22 = s
        if transpose:
            r00, r01, r02 = rot[0, 0], rot[1, 0], rot[2, 0]
            r10, r11, r12 = rot[0, 1], rot[1, 1], rot[2, 1]
            r20, r21, r22 = rot[0, 2], rot[1, 2], rot[2, 2]
        else:
            r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
            r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
            r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
        # b = r s, then b r^T (upper triangle)
        b00, b01, b02 = (
            r00 * a00 + r01 * a01 + r02 * a02,
            r00 * a01 + r01 * a11 + r02 * a12,
            r00 * a02 + r01 * a12 + r02 * a22,
        )
        b10, b11, b12 = (
            r10 * a00 + r11 * a01 + r12 * a02,
            r10 * a01 + r11 * a11 + r12 * a12,
            r10 * a02 + r11 * a12 + r12 * a22,
        )
        b20, b21, b22 = (
            r20 * a00 + r21 * a01 + r22 * a02,
            r20 * a01 + r21 * a11 + r22 * a12,
            r20 * a02 + r21 * a12 + r22 * a22,
        )
        return (
            b00 * r00 + b01 * r01 + b02 * r02,
            b00 * r10 + b01 * r11 + b02 * r12,
            b00 * r20 + b01 * r21 + b02 * r22,
            b10 * r10 + b11 * r11 + b12 * r12,
            b10 * r20 + b11 * r21 + b12 * r22,
            b20 * r20 + b21 * r21 + b22 * r22,
        )

    @njit(cache=True)
    def _unit_quat(quats, g):
        """``(w, x, y, z, norm)``: quaternion ``g`` normalised as ``F.normalize`` does (eps 1e-12)."""
        w, x, y, z = quats[g, 0], quats[g, 1], quats[g, 2], quats[g, 3]
        n = math.sqrt(w * w + x * x + y * y + z * z)
        d = max(n, _QUAT_EPS)
        return w / d, x / d, y / d, z / d, n

    @njit(cache=True)
    def _rotation(w, x, y, z):
        """The 3x3 rotation (row-major 9-tuple) of the unit quaternion ``(w, x, y, z)``."""
        return (
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        )

    @njit(cache=True)
    def _world_covariance(g, covs, quats, scales, from_quats):
        """Gaussian ``g``'s world covariance as a 6-tuple: ``R S S R^T``, or the given one symmetrised."""
        if not from_quats:
            c = covs
            return (
                c[g, 0, 0],
                0.5 * (c[g, 0, 1] + c[g, 1, 0]),
                0.5 * (c[g, 0, 2] + c[g, 2, 0]),
                c[g, 1, 1],
                0.5 * (c[g, 1, 2] + c[g, 2, 1]),
                c[g, 2, 2],
            )
        w, x, y, z, _ = _unit_quat(quats, g)
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = _rotation(w, x, y, z)
        s0, s1, s2 = scales[g, 0] ** 2, scales[g, 1] ** 2, scales[g, 2] ** 2
        return (
            r0 * r0 * s0 + r1 * r1 * s1 + r2 * r2 * s2,
            r0 * r3 * s0 + r1 * r4 * s1 + r2 * r5 * s2,
            r0 * r6 * s0 + r1 * r7 * s1 + r2 * r8 * s2,
            r3 * r3 * s0 + r4 * r4 * s1 + r5 * r5 * s2,
            r3 * r6 * s0 + r4 * r7 * s1 + r5 * r8 * s2,
            r6 * r6 * s0 + r7 * r7 * s1 + r8 * r8 * s2,
        )

    @njit(cache=True)
    def _camera_mean(g, means, rot, trans):
        """``R m + t`` of Gaussian ``g``: its camera-frame mean ``(x, y, z)``."""
        m0, m1, m2 = means[g, 0], means[g, 1], means[g, 2]
        return (
            rot[0, 0] * m0 + rot[0, 1] * m1 + rot[0, 2] * m2 + trans[0],
            rot[1, 0] * m0 + rot[1, 1] * m1 + rot[1, 2] * m2 + trans[1],
            rot[2, 0] * m0 + rot[2, 1] * m1 + rot[2, 2] * m2 + trans[2],
        )

    @njit(cache=True)
    def _jacobian(x, y, z, cam):
        """Pinhole ``(ja, jb, jd, je, tx, ty)``: ``J = [[ja, 0, jb], [0, jd, je]]`` with gsplat's
        clamp of ``x/z``, ``y/z`` to 1.3x the field of view."""
        fx, fy = cam[0], cam[1]
        tx = z * min(max(x / z, -cam[5]), cam[4])
        ty = z * min(max(y / z, -cam[7]), cam[6])
        return fx / z, -fx * tx / (z * z), fy / z, -fy * ty / (z * z), tx, ty

    @njit(cache=True)
    def _cov2d(x, y, z, sc, cam, pinhole):
        """``(s00, s01, s11)`` of ``J sc J^T`` before ``eps2d``; ``sc`` the camera-frame 6-tuple."""
        c00, c01, c02, c11, c12, c22 = sc
        if not pinhole:
            fx, fy = cam[0], cam[1]
            return fx * fx * c00, fx * fy * c01, fy * fy * c11
        ja, jb, jd, je, _, _ = _jacobian(x, y, z, cam)
        s00 = ja * ja * c00 + 2.0 * ja * jb * c02 + jb * jb * c22
        s01 = ja * jd * c01 + ja * je * c02 + jb * jd * c12 + jb * je * c22
        s11 = jd * jd * c11 + 2.0 * jd * je * c12 + je * je * c22
        return s00, s01, s11

    @njit(parallel=True, cache=True)
    def project_forward_kernel(
        means, covs, quats, scales, opac, from_quats, rot, trans, cam, pinhole,
        means2d, conics, depths, visible, smax,
    ):  # fmt: skip
        """Per Gaussian: ``means2d [N, 2]``, ``conics [N, 3]``, ``depths [N]``, ``visible [N]`` and
        ``smax [N]``, the largest 2D standard deviation (for the renderer's unit-mistake warning).

        ``cam`` is ``(fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg, width, height,
        eps2d, near, far)``.
        """
        width, height, eps2d, near, far = cam[8], cam[9], cam[10], cam[11], cam[12]
        for g in prange(means.shape[0]):
            sc = _conjugate(rot, _world_covariance(g, covs, quats, scales, from_quats), False)
            x, y, z = _camera_mean(g, means, rot, trans)
            in_depth = near < z < far
            if pinhole:
                zs = z if in_depth else 1.0  # culled: finite values, never read
                u, v = cam[0] * x / zs + cam[2], cam[1] * y / zs + cam[3]
            else:
                zs = z
                u, v = cam[0] * x + cam[2], cam[1] * y + cam[3]
            s00, s01, s11 = _cov2d(x, y, zs, sc, cam, pinhole)
            s00, s11 = s00 + eps2d, s11 + eps2d
            det = s00 * s11 - s01 * s01
            finite = math.isfinite(s00) and math.isfinite(s01) and math.isfinite(s11) and math.isfinite(det)
            valid = in_depth and det > 0.0 and s00 > 0.0 and finite
            det_safe = det if valid else 1.0
            means2d[g, 0], means2d[g, 1] = u, v
            conics[g, 0], conics[g, 1], conics[g, 2] = s11 / det_safe, -s01 / det_safe, s00 / det_safe
            depths[g] = z
            rad_x, rad_y = 0.0, 0.0
            if valid:
                rad_x = min(np.ceil(RADIUS_SIGMAS * math.sqrt(max(s00, 0.0))), _RADIUS_MAX)
                rad_y = min(np.ceil(RADIUS_SIGMAS * math.sqrt(max(s11, 0.0))), _RADIUS_MAX)
            inside = u + rad_x > 0.0 and u - rad_x < width and v + rad_y > 0.0 and v - rad_y < height
            visible[g] = valid and inside and opac[g] >= ALPHA_MIN
            smax[g] = math.sqrt(max(max(s00, s11), 0.0)) if finite else 0.0

    @njit(cache=True)
    def _conic_vjp(s00, s01, s11, va, vb, vc):
        """``(v_s00, v_s01, v_s11)`` from the gradient of the conic ``(s11, -s01, s00) / det``."""
        det = s00 * s11 - s01 * s01
        inv = 1.0 / det
        v_det = -(va * s11 - vb * s01 + vc * s00) * inv * inv
        return vc * inv + v_det * s11, -vb * inv - 2.0 * v_det * s01, va * inv + v_det * s00

    @njit(cache=True)
    def _pinhole_vjp(x, y, z, sc, cam, v_s00, v_s01, v_s11, v_u, v_v):
        """``(v_x, v_y, v_z, v_sc)`` of the pinhole 2D mean and covariance; ``v_sc`` a symmetric
        6-tuple (the torch projection reads the upper triangle: its gradient, symmetrised)."""
        fx, fy = cam[0], cam[1]
        ja, jb, jd, je, tx, ty = _jacobian(x, y, z, cam)
        c00, c01, c02, c11, c12, c22 = sc
        v_sc = (
            v_s00 * ja * ja,
            0.5 * v_s01 * ja * jd,
            0.5 * (2.0 * ja * jb * v_s00 + ja * je * v_s01),
            v_s11 * jd * jd,
            0.5 * (jb * jd * v_s01 + 2.0 * jd * je * v_s11),
            jb * jb * v_s00 + jb * je * v_s01 + je * je * v_s11,
        )
        v_ja = v_s00 * (2.0 * ja * c00 + 2.0 * jb * c02) + v_s01 * (jd * c01 + je * c02)
        v_jb = v_s00 * (2.0 * ja * c02 + 2.0 * jb * c22) + v_s01 * (jd * c12 + je * c22)
        v_jd = v_s01 * (ja * c01 + jb * c12) + v_s11 * (2.0 * jd * c11 + 2.0 * je * c12)
        v_je = v_s01 * (ja * c02 + jb * c22) + v_s11 * (2.0 * jd * c12 + 2.0 * je * c22)
        z2, z3 = z * z, z * z * z
        v_x, v_y = fx / z * v_u, fy / z * v_v
        v_z = -fx * x / z2 * v_u - fy * y / z2 * v_v
        v_z += -fx / z2 * v_ja + 2.0 * fx * tx / z3 * v_jb - fy / z2 * v_jd + 2.0 * fy * ty / z3 * v_je
        v_tx, v_ty = -fx / z2 * v_jb, -fy / z2 * v_je
        # tx = z clamp(x / z): the clamp passes a gradient only inside its limits (as torch's does).
        rx, ry = x / z, y / z
        v_z += min(max(rx, -cam[5]), cam[4]) * v_tx + min(max(ry, -cam[7]), cam[6]) * v_ty
        if -cam[5] <= rx <= cam[4]:
            v_x += v_tx
            v_z -= rx * v_tx
        if -cam[7] <= ry <= cam[6]:
            v_y += v_ty
            v_z -= ry * v_ty
        return v_x, v_y, v_z, v_sc

    @njit(cache=True)
    def _quat_scale_vjp(g, quats, scales, v_sig, v_quats, v_scales):
        """Row ``g`` of the gradients of ``sig = R S S R^T`` from a symmetric 6-tuple ``v_sig``."""
        w, x, y, z, n = _unit_quat(quats, g)
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = _rotation(w, x, y, z)
        a00, a01, a02, a11, a12, a22 = v_sig
        # sig = M M^T with M = R diag(s): v_M = (v_sig + v_sig^T) M = 2 v_sig R diag(s) = P diag(s).
        p00, p01, p02 = (
            2 * (a00 * r0 + a01 * r3 + a02 * r6),
            2 * (a00 * r1 + a01 * r4 + a02 * r7),
            2 * (a00 * r2 + a01 * r5 + a02 * r8),
        )
        p10, p11, p12 = (
            2 * (a01 * r0 + a11 * r3 + a12 * r6),
            2 * (a01 * r1 + a11 * r4 + a12 * r7),
            2 * (a01 * r2 + a11 * r5 + a12 * r8),
        )
        p20, p21, p22 = (
            2 * (a02 * r0 + a12 * r3 + a22 * r6),
            2 * (a02 * r1 + a12 * r4 + a22 * r7),
            2 * (a02 * r2 + a12 * r5 + a22 * r8),
        )
        s0, s1, s2 = scales[g, 0], scales[g, 1], scales[g, 2]
        v_scales[g, 0] = s0 * (p00 * r0 + p10 * r3 + p20 * r6)
        v_scales[g, 1] = s1 * (p01 * r1 + p11 * r4 + p21 * r7)
        v_scales[g, 2] = s2 * (p02 * r2 + p12 * r5 + p22 * r8)
        # v_R = v_M diag(s) = P diag(s^2)
        v00, v01, v02 = p00 * s0 * s0, p01 * s1 * s1, p02 * s2 * s2
        v10, v11, v12 = p10 * s0 * s0, p11 * s1 * s1, p12 * s2 * s2
        v20, v21, v22 = p20 * s0 * s0, p21 * s1 * s1, p22 * s2 * s2
        vw = 2.0 * (-z * v01 + y * v02 + z * v10 - x * v12 - y * v20 + x * v21)
        vx = 2.0 * (y * v01 + z * v02 + y * v10 - 2.0 * x * v11 - w * v12 + z * v20 + w * v21 - 2.0 * x * v22)
        vy = 2.0 * (
            -2.0 * y * v00 + x * v01 + w * v02 + x * v10 + z * v12 - w * v20 + z * v21 - 2.0 * y * v22
        )
        vz = 2.0 * (
            -2.0 * z * v00 - w * v01 + x * v02 + w * v10 - 2.0 * z * v11 + y * v12 + x * v20 + y * v21
        )
        # F.normalize divides by max(|p|, eps); below eps the clamp passes no gradient to the norm.
        dot = (w * vw + x * vx + y * vy + z * vz) if n >= _QUAT_EPS else 0.0
        d = max(n, _QUAT_EPS)
        v_quats[g, 0] = (vw - w * dot) / d
        v_quats[g, 1] = (vx - x * dot) / d
        v_quats[g, 2] = (vy - y * dot) / d
        v_quats[g, 3] = (vz - z * dot) / d

    @njit(cache=True)
    def _zero_row(g, from_quats, v_means, v_covs, v_quats, v_scales):
        for k in range(3):
            v_means[g, k] = 0.0
        if from_quats:
            for k in range(4):
                v_quats[g, k] = 0.0
            for k in range(3):
                v_scales[g, k] = 0.0
        else:
            for p in range(3):
                for q in range(3):
                    v_covs[g, p, q] = 0.0

    @njit(parallel=True, cache=True)
    def project_backward_kernel(
        means, covs, quats, scales, from_quats, rot, trans, cam, pinhole, visible,
        v_means2d, v_conics, v_depths, v_means, v_covs, v_quats, v_scales,
    ):  # fmt: skip
        """The gradients of :func:`project_forward_kernel`'s outputs per visible Gaussian (zero elsewhere)."""
        eps2d = cam[10]
        for g in prange(means.shape[0]):
            if not visible[g]:
                _zero_row(g, from_quats, v_means, v_covs, v_quats, v_scales)
                continue
            sc = _conjugate(rot, _world_covariance(g, covs, quats, scales, from_quats), False)
            x, y, z = _camera_mean(g, means, rot, trans)
            s00, s01, s11 = _cov2d(x, y, z, sc, cam, pinhole)
            v_s00, v_s01, v_s11 = _conic_vjp(
                s00 + eps2d, s01, s11 + eps2d, v_conics[g, 0], v_conics[g, 1], v_conics[g, 2]
            )
            if pinhole:
                v_x, v_y, v_z, v_sc = _pinhole_vjp(
                    x, y, z, sc, cam, v_s00, v_s01, v_s11, v_means2d[g, 0], v_means2d[g, 1]
                )
            else:
                fx, fy = cam[0], cam[1]
                v_x, v_y, v_z = fx * v_means2d[g, 0], fy * v_means2d[g, 1], 0.0
                v_sc = (fx * fx * v_s00, 0.5 * fx * fy * v_s01, 0.0, fy * fy * v_s11, 0.0, 0.0)
            v_z += v_depths[g]
            # mean_c = R m + t, sc = R sig R^T: v_m = R^T v_mean_c, v_sig = R^T v_sc R.
            for p in range(3):
                v_means[g, p] = rot[0, p] * v_x + rot[1, p] * v_y + rot[2, p] * v_z
            v_sig = _conjugate(rot, v_sc, True)
            if from_quats:
                _quat_scale_vjp(g, quats, scales, v_sig, v_quats, v_scales)
            else:  # sig = (cov + cov^T) / 2 is symmetric: so is its gradient
                for p in range(3):
                    for q in range(3):
                        v_covs[g, p, q] = _sym(v_sig, p, q)


def _camera_arrays(camera, width: int, height: int, eps2d: float, near: float, far: float):
    """``(rot [3, 3], trans [3], cam [13], pinhole)`` in float64 for the kernels."""
    w2c = camera.world_to_cam.detach().to(torch.float64).cpu().numpy()
    K = camera.intrinsics.detach().to(torch.float64).cpu().numpy()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # gsplat's Jacobian clamp: 1.3x the field of view (used by pinhole cameras only).
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lims = (
        (width - cx) / fx + 0.3 * tan_x,
        cx / fx + 0.3 * tan_x,
        (height - cy) / fy + 0.3 * tan_y,
        cy / fy + 0.3 * tan_y,
    )
    cam = np.array([fx, fy, cx, cy, *lims, width, height, eps2d, near, far], np.float64)
    return (
        np.ascontiguousarray(w2c[:3, :3]),
        np.ascontiguousarray(w2c[:3, 3]),
        cam,
        isinstance(camera, PinholeCamera),
    )


class NumbaProjection(torch.autograd.Function):
    """``(means2d, conics, depths, visible, smax)`` of Gaussians in one camera (see the module doc)."""

    @staticmethod
    def forward(ctx, means, shape_a, shape_b, opacities, camera_arrays, from_quats):
        rot, trans, cam, pinhole = camera_arrays
        N, dtype = means.shape[0], means.dtype
        m, a, b = as_numpy(means), as_numpy(shape_a), as_numpy(shape_b)
        covs, quats, scales = (
            (np.empty((0, 3, 3), m.dtype), a, b)
            if from_quats
            else (a, np.empty((0, 4), m.dtype), np.empty((0, 3), m.dtype))
        )
        # Filled here, not first touched by the kernel's threads at once (see ``prefaulted``).
        means2d, conics = prefaulted((N, 2), m.dtype), prefaulted((N, 3), m.dtype)
        depths, visible, smax = prefaulted(N, m.dtype), prefaulted(N, np.bool_), prefaulted(N, np.float64)
        with kernel_call():
            project_forward_kernel(
                m, covs, quats, scales, as_numpy(opacities), from_quats, rot, trans, cam, pinhole,
                means2d, conics, depths, visible, smax,
            )  # fmt: skip
        ctx.arrays = (m, covs, quats, scales, from_quats, rot, trans, cam, pinhole, visible)
        ctx.dtype = dtype
        visible_t, smax_t = torch.from_numpy(visible), torch.from_numpy(smax)
        ctx.mark_non_differentiable(visible_t, smax_t)
        return (
            torch.from_numpy(means2d),
            torch.from_numpy(conics),
            torch.from_numpy(depths),
            visible_t,
            smax_t,
        )

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_visible, _v_smax):
        m, covs, quats, scales, from_quats, rot, trans, cam, pinhole, visible = ctx.arrays
        N = m.shape[0]

        def grad(t, shape):
            return np.zeros(shape, m.dtype) if t is None else as_numpy(t.to(ctx.dtype))

        v_means = prefaulted((N, 3), m.dtype)
        v_covs, v_quats, v_scales = (
            prefaulted(covs.shape, m.dtype),
            prefaulted(quats.shape, m.dtype),
            prefaulted(scales.shape, m.dtype),
        )
        with kernel_call():
            project_backward_kernel(
                m, covs, quats, scales, from_quats, rot, trans, cam, pinhole, visible,
                grad(v_means2d, (N, 2)), grad(v_conics, (N, 3)), grad(v_depths, (N,)),
                v_means, v_covs, v_quats, v_scales,
            )  # fmt: skip
        v_a, v_b = (v_quats, v_scales) if from_quats else (v_covs, None)
        return (
            torch.from_numpy(v_means),
            torch.from_numpy(v_a),
            None if v_b is None else torch.from_numpy(v_b),
            None,
            None,
            None,
        )


def numba_project(
    means: torch.Tensor,
    opacities: torch.Tensor,
    camera: PinholeCamera | OrthoCamera,
    width: int,
    height: int,
    *,
    covariances: torch.Tensor | None = None,
    quats: torch.Tensor | None = None,
    scales: torch.Tensor | None = None,
    eps2d: float,
    near: float,
    far: float,
):
    """Project ``means [N, 3]`` with ``covariances [N, 3, 3]`` or ``quats [N, 4]`` plus ``scales [N, 3]``.

    Returns ``(means2d [N, 2], conics [N, 3], depths [N], visible [N] bool, smax [N] float64)``,
    the first three differentiable in the means and the shape inputs (through visible Gaussians).
    """
    from_quats = covariances is None
    shape_a = quats if from_quats else covariances
    shape_b = scales if from_quats else means.new_empty(0)
    arrays = _camera_arrays(camera, int(width), int(height), float(eps2d), float(near), float(far))
    dtype = means.dtype
    return NumbaProjection.apply(means, shape_a.to(dtype), shape_b.to(dtype), opacities, arrays, from_quats)
