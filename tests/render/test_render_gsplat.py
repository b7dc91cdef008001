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
