"""Projection and backend selection against gsplat 1.5.3 (skipped when gsplat is not installed).

gsplat's CUDA entry points cannot run here; its pure-torch ``_fully_fused_projection`` runs
on CPU and is the reference for ``means2d``, conics, depths and radii.
"""

import pytest
import torch
from render_reference import random_scene

from bevkit.geometry import BEVGrid
from bevkit.render import OrthoCamera, PinholeCamera, project_gaussians, quat_scale_to_covariance

gsplat_torch = pytest.importorskip("gsplat.cuda._torch_impl")


def _scene(kind):
    dt = torch.float64
    if kind == "ortho":
        grid = BEVGrid()
        cam = OrthoCamera.bev(grid, height=3.0, dtype=dt)
        means, quats, scales, _, _ = random_scene(
            400, seed=21, dtype=dt, camera="bev", spread=110.0, scale=(0.05, 2.0)
        )
        return means, quat_scale_to_covariance(quats, scales), cam, grid.n_y, grid.n_x
    pose = torch.eye(4, dtype=dt)
    pose[:3, :3] = torch.tensor(
        [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=dt
    )  # ego -> OpenCV
    pose[:3, 3] = torch.tensor([0.2, 1.5, -1.0], dtype=dt)
    cam = PinholeCamera(
        torch.tensor([[400.0, 0.0, 241.0], [0.0, 410.0, 113.0], [0.0, 0.0, 1.0]], dtype=dt), pose
    )
    g = torch.Generator().manual_seed(22)
    means = torch.cat(
        [torch.rand(400, 1, generator=g) * 40 - 5, (torch.rand(400, 2, generator=g) - 0.5) * 30], 1
    )
    quats = torch.randn(400, 4, generator=g)
    scales = 0.05 + torch.rand(400, 3, generator=g)
    return means.to(dt), quat_scale_to_covariance(quats.to(dt), scales.to(dt)), cam, 480, 224


@pytest.mark.parametrize("kind", ["pinhole", "ortho"])
def test_projection_matches_gsplat_fully_fused_projection(kind):
    means, cov, cam, W, H = _scene(kind)
    ours = project_gaussians(means, cov, cam, W, H)
    radii, means2d, depths, conics, _ = gsplat_torch._fully_fused_projection(
        means,
        cov,
        cam.world_to_cam[None],
        cam.intrinsics[None],
        W,
        H,
        eps2d=0.3,
        near_plane=0.01,
        far_plane=1e10,
        camera_model=kind,
    )
    radii, means2d, depths, conics = radii[0], means2d[0], depths[0], conics[0]
    visible = (radii > 0).all(dim=-1)
    assert 50 < int(visible.sum()) < 400, "the scene must have both kept and culled Gaussians"
    assert torch.equal(ours.visible, visible)
    assert torch.equal(ours.radii, radii.to(torch.int32))
    torch.testing.assert_close(ours.depths, depths)
    torch.testing.assert_close(ours.means2d[visible], means2d[visible])
    torch.testing.assert_close(ours.conics[visible], conics[visible])


def test_quaternion_covariance_matches_gsplat():
    g = torch.Generator().manual_seed(3)
    quats, scales = (
        torch.randn(64, 4, generator=g, dtype=torch.float64),
        torch.rand(64, 3, generator=g, dtype=torch.float64),
    )
    covars, _ = gsplat_torch._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    torch.testing.assert_close(quat_scale_to_covariance(quats, scales), covars)


def _fake_gsplat_rasterization(calls):
    """A stand-in for ``gsplat.rasterization`` with its documented layout, rendering with the torch backend.

    Outputs are ``[..., C, H, W, D + 1]`` (render_mode "RGB+D": colours then accumulated
    depth) and alphas ``[..., C, H, W, 1]``; leading batch dims pair Gaussians with cameras.
    """
    from bevkit.render import rasterize_gaussians_batched

    def rasterization(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        width,
        height,
        *,
        near_plane,
        far_plane,
        eps2d,
        backgrounds,
        render_mode,
        camera_model,
        covars,
    ):
        calls.append(
            dict(
                means=means.shape,
                viewmats=viewmats.shape,
                Ks=Ks.shape,
                render_mode=render_mode,
                camera_model=camera_model,
                backgrounds=None if backgrounds is None else backgrounds.shape,
            )
        )
        assert render_mode == "RGB+D"
        make = PinholeCamera if camera_model == "pinhole" else None

        def cams(vm, K):
            if make is not None:
                return [make(K[i], vm[i]) for i in range(vm.shape[0])]
            return [
                OrthoCamera(float(K[i, 0, 0]), float(K[i, 1, 1]), float(K[i, 0, 2]), float(K[i, 1, 2]), vm[i])
                for i in range(vm.shape[0])
            ]

        per_view = means.dim() == 3
        if per_view:
            outs = [
                rasterize_gaussians_batched(
                    means[v],
                    opacities[v],
                    colors[v],
                    cams(viewmats[v], Ks[v]),
                    width,
                    height,
                    quats=None if quats is None else quats[v],
                    scales=None if scales is None else scales[v],
                    covariances=None if covars is None else covars[v],
                    background=None if backgrounds is None else backgrounds[v],
                    backend="torch",
                    near=near_plane,
                    far=far_plane,
                    eps2d=eps2d,
                )
                for v in range(means.shape[0])
            ]
            rgb = torch.stack([torch.cat([o.features, o.depth[..., None]], -1) for o in outs])
            return rgb, torch.stack([o.alpha[..., None] for o in outs]), {}
        o = rasterize_gaussians_batched(
            means,
            opacities,
            colors,
            cams(viewmats, Ks),
            width,
            height,
            quats=quats,
            scales=scales,
            covariances=covars,
            background=backgrounds,
            backend="torch",
            near=near_plane,
            far=far_plane,
            eps2d=eps2d,
        )
        return torch.cat([o.features, o.depth[..., None]], -1), o.alpha[..., None], {}

    return rasterization


@pytest.mark.parametrize("per_view", [False, True])
def test_gsplat_backend_maps_rgb_plus_d_outputs(monkeypatch, per_view):
    """The CUDA path cannot run here; with gsplat.rasterization replaced by a faithful stand-in, the
    wrapper's argument shapes and its mapping of "RGB+D" to features, depth and alpha are checked."""
    import gsplat

    from bevkit.render.gsplat_backend import rasterize_gsplat

    calls = []
    monkeypatch.setattr(gsplat, "rasterization", _fake_gsplat_rasterization(calls))
    means, quats, scales, opac, feats = random_scene(
        60, seed=8, dtype=torch.float32, camera="pinhole", scale=(0.05, 0.3), channels=4
    )
    K = torch.tensor([[60.0, 0.0, 48.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]])
    cams = []
    for k in range(2):
        pose = torch.eye(4)
        pose[0, 3] = 0.2 * k
        cams.append(PinholeCamera(K, pose))
    bg = torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8]])
    if per_view:
        means, quats, scales = means.expand(2, 60, 3), quats.expand(2, 60, 4), scales.expand(2, 60, 3)
        opac, feats = opac.expand(2, 60), feats.expand(2, 60, 4)
    f, d, a = rasterize_gsplat(
        means,
        opac,
        feats,
        cams,
        96,
        64,
        covariances=None,
        quats=quats,
        scales=scales,
        background=bg,
        near=0.01,
        far=1e10,
        eps2d=0.3,
    )
    assert calls[0]["render_mode"] == "RGB+D" and calls[0]["camera_model"] == "pinhole"
    assert calls[0]["viewmats"] == ((2, 1, 4, 4) if per_view else (2, 4, 4))
    assert calls[0]["backgrounds"] == ((2, 1, 4) if per_view else (2, 4))
    from bevkit.render import rasterize_gaussians_batched

    ref = rasterize_gaussians_batched(
        means, opac, feats, cams, 96, 64, quats=quats, scales=scales, background=bg, backend="torch"
    )
    assert f.shape == (2, 64, 96, 4) and d.shape == (2, 64, 96) and a.shape == (2, 64, 96)
    torch.testing.assert_close(f, ref.features)
    torch.testing.assert_close(d, ref.depth)
    torch.testing.assert_close(a, ref.alpha)
    assert a.max() > 0.5


def test_gsplat_backend_passes_the_ortho_model(monkeypatch):
    import gsplat

    from bevkit.render import rasterize_gaussians
    from bevkit.render.gsplat_backend import rasterize_gsplat

    calls = []
    monkeypatch.setattr(gsplat, "rasterization", _fake_gsplat_rasterization(calls))
    means, quats, scales, opac, feats = random_scene(
        80, seed=9, dtype=torch.float32, camera="bev", spread=40.0
    )
    cam = OrthoCamera.bev(BEVGrid(), height=3.0)
    cov = quat_scale_to_covariance(quats, scales)
    f, d, a = rasterize_gsplat(
        means,
        opac,
        feats,
        [cam],
        200,
        200,
        covariances=cov,
        quats=None,
        scales=None,
        background=None,
        near=0.01,
        far=1e10,
        eps2d=0.3,
    )
    assert calls[0]["camera_model"] == "ortho" and calls[0]["backgrounds"] is None
    ref = rasterize_gaussians(means, opac, feats, cam, 200, 200, covariances=cov, backend="torch")
    torch.testing.assert_close(f[0], ref.features)
    torch.testing.assert_close(d[0], ref.depth)
    assert a[0].max() > 0.3
