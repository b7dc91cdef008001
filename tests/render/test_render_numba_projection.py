"""The compiled fused projection equals the torch projection: values, culling and gradients."""

import math

import pytest
import torch

from bevkit.geometry import BEVGrid, invert_rigid, make_transform
from bevkit.render import OrthoCamera, PinholeCamera
from bevkit.render.project_numba import numba_project
from bevkit.render.projection import project_gaussians, quat_scale_to_covariance

SETTINGS = dict(eps2d=0.3, near=0.01, far=1e10)


def _pinhole(yaw_deg=30.0, width=64, height=48):
    """A camera 1.5 m up looking along ego ``yaw``, f = 50 px on a ``width x height`` image."""
    yaw = math.radians(yaw_deg)
    fwd, right = [math.cos(yaw), math.sin(yaw), 0.0], [math.sin(yaw), -math.cos(yaw), 0.0]
    R = [[right[i], 0.0 if i < 2 else -1.0, fwd[i]] for i in range(3)]
    K = torch.tensor([[50.0, 0.0, 0.47 * width], [0.0, 52.0, 0.55 * height], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, invert_rigid(torch.tensor(make_transform(R, [0.3, -0.2, 1.5]))))


def _gaussians(n, dtype, seed=0):
    """Means spread around the ego frame (many outside either camera's view), random shapes."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([15.0, 15.0, 2.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = 0.05 + torch.rand(n, 3, generator=g, dtype=dtype)
    opac = torch.rand(n, generator=g, dtype=dtype)  # some below 1/255: culled
    return means, quats, scales, opac


CAMERAS = {"ortho": (lambda: OrthoCamera.bev(BEVGrid(), height=3.0), 200, 200), "pinhole": (_pinhole, 64, 48)}


def _both(camera_name, dtype, from_quats):
    make, width, height = CAMERAS[camera_name]
    cam = make().to(dtype=dtype)
    means, quats, scales, opac = (t.requires_grad_() for t in _gaussians(3000, dtype))
    cov = quat_scale_to_covariance(quats, scales)
    ref = project_gaussians(means, cov, cam, width, height, opacities=opac, **SETTINGS)
    shape = dict(quats=quats, scales=scales) if from_quats else dict(covariances=cov)
    got = numba_project(means, opac, cam, width, height, **shape, **SETTINGS)
    inputs = (means, quats, scales) if from_quats else (means, cov)
    return ref, got, inputs


@pytest.mark.parametrize("from_quats", [True, False], ids=["quats", "covariances"])
@pytest.mark.parametrize("camera_name", ["ortho", "pinhole"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_fused_projection_equals_the_torch_projection(camera_name, dtype, from_quats):
    ref, (means2d, conics, depths, visible, sigma_max), inputs = _both(camera_name, dtype, from_quats)
    assert torch.equal(visible, ref.visible)
    assert 0 < int(visible.sum()) < visible.numel()  # some culled, some kept
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-6, atol=1e-5)
    v = visible
    for got, want in ((means2d, ref.means2d), (conics, ref.conics), (depths, ref.depths)):
        torch.testing.assert_close(got[v], want[v], **tol)
    want_sigma = ref.cov2d.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(0).sqrt()
    torch.testing.assert_close(sigma_max[v].to(dtype), want_sigma[v].detach(), **tol)
    # Gradients of a random loss on the visible Gaussians' outputs (the renderer reads no others).
    g = torch.Generator().manual_seed(1)
    w2, wc, wd = (
        torch.randn(t.shape, generator=g, dtype=dtype) * v.view(-1, *[1] * (t.dim() - 1))
        for t in (means2d, conics, depths)
    )

    def loss(m2, c, d):
        return (m2 * w2).sum() + (c * wc).sum() + (d * wd).sum()

    want_grads = torch.autograd.grad(loss(ref.means2d, ref.conics, ref.depths), inputs, retain_graph=True)
    got_grads = torch.autograd.grad(loss(means2d, conics, depths), inputs)
    grad_tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-4)
    for got, want in zip(got_grads, want_grads, strict=True):
        scale = want.abs().max()
        torch.testing.assert_close(got / scale, want / scale, **grad_tol)


def test_pinhole_scene_exercises_the_jacobian_clamp():
    """The test scene has visible Gaussians whose x/z lies outside gsplat's 1.3x field of view limit."""
    make, width, height = CAMERAS["pinhole"]
    cam = make().to(dtype=torch.float64)
    means, *_ = _gaussians(3000, torch.float64)
    p = means @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
    fx, cx = float(cam.K[0, 0]), float(cam.K[0, 2])
    lim_pos, lim_neg = (width - cx) / fx + 0.3 * 0.5 * width / fx, cx / fx + 0.3 * 0.5 * width / fx
    ref, *_ = _both("pinhole", torch.float64, True)
    ratio = p[:, 0] / p[:, 2]
    clamped = ref.visible & ((ratio > lim_pos) | (ratio < -lim_neg))
    assert clamped.sum() >= 3


@pytest.mark.parametrize("camera_name", ["ortho", "pinhole"])
def test_fused_projection_gradcheck(camera_name):
    make, width, height = CAMERAS[camera_name]
    cam = make().to(dtype=torch.float64)
    means, quats, scales, opac = _gaussians(400, torch.float64, seed=3)
    visible = numba_project(means, opac, cam, width, height, quats=quats, scales=scales, **SETTINGS)[3]
    keep = torch.nonzero(visible).squeeze(1)[:12]
    means, quats, scales, opac = (t[keep].clone().requires_grad_() for t in (means, quats, scales, opac))

    def f(m, q, s):
        m2, c, d, _, _ = numba_project(m, opac, cam, width, height, quats=q, scales=s, **SETTINGS)
        return m2, c, d

    assert torch.autograd.gradcheck(f, (means, quats, scales), eps=1e-6, atol=1e-6, rtol=1e-5)
