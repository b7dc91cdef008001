"""The two camera models the rasteriser renders through: pinhole and orthographic.

Both carry a rigid ``world_to_cam [4, 4]`` into an OpenCV camera frame (x right, y down,
z forward) and intrinsics in pixels under the half-pixel rule of ``docs/conventions.md``
(pixel ``(row i, col j)`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)``). The "world"
is whatever frame the Gaussian means are in; for bevkit that is the ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from bevkit.geometry import BEVGrid, bev_camera_ego_to_cam

__all__ = ["PinholeCamera", "OrthoCamera", "Camera"]


def _check_rigid(world_to_cam: torch.Tensor, owner: str) -> torch.Tensor:
    if not isinstance(world_to_cam, torch.Tensor):
        world_to_cam = torch.as_tensor(world_to_cam, dtype=torch.float32)
    if world_to_cam.shape != (4, 4):
        raise ValueError(
            f"{owner}.world_to_cam must be [4, 4], got {tuple(world_to_cam.shape)}; "
            "pass one camera per object and use a list for several views"
        )
    if not torch.isfinite(world_to_cam).all():
        raise ValueError(f"{owner}.world_to_cam has NaN or inf entries")
    return world_to_cam


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera: ``[u, v, 1]^T ~ K (world_to_cam @ p)[:3]``, depth = camera z.

    Attributes:
        K: ``[3, 3]`` intrinsics in pixels (skew is ignored, as gsplat does).
        world_to_cam: ``[4, 4]`` rigid transform, world (ego) frame to OpenCV camera frame.
    """

    K: torch.Tensor
    world_to_cam: torch.Tensor
    model: ClassVar[str] = "pinhole"

    def __post_init__(self) -> None:
        K = self.K if isinstance(self.K, torch.Tensor) else torch.as_tensor(self.K, dtype=torch.float32)
        if K.shape != (3, 3):
            raise ValueError(f"PinholeCamera.K must be [3, 3], got {tuple(K.shape)}")
        if not torch.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(
                "PinholeCamera.K must be finite with positive focal lengths fx = K[0, 0], "
                f"fy = K[1, 1]; got fx={float(K[0, 0])}, fy={float(K[1, 1])}"
            )
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "world_to_cam", _check_rigid(self.world_to_cam, "PinholeCamera"))

    @property
    def intrinsics(self) -> torch.Tensor:
        """``[3, 3]`` intrinsics, the matrix gsplat takes as ``Ks``."""
        return self.K

    def to(self, device=None, dtype=None) -> PinholeCamera:
        return PinholeCamera(
            self.K.to(device=device, dtype=dtype), self.world_to_cam.to(device=device, dtype=dtype)
        )


@dataclass(frozen=True)
class OrthoCamera:
    """An orthographic camera: ``u = fx x_c + cx``, ``v = fy y_c + cy``, depth = camera z.

    ``(x_c, y_c, z_c) = world_to_cam @ p``. Points with ``z_c <= near`` (behind the camera,
    or above the BEV camera) are culled, which makes the camera height a filter.

    Attributes:
        fx, fy: pixels per metre.
        cx, cy: pixel position of the camera axis.
        world_to_cam: ``[4, 4]`` rigid transform, world (ego) frame to camera frame.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    world_to_cam: torch.Tensor
    model: ClassVar[str] = "ortho"

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError(f"OrthoCamera.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(
                f"OrthoCamera.fx and fy must be positive pixels per metre, got {self.fx}, {self.fy}"
            )
        object.__setattr__(self, "world_to_cam", _check_rigid(self.world_to_cam, "OrthoCamera"))

    @property
    def intrinsics(self) -> torch.Tensor:
        """``[3, 3]`` matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, gsplat's ortho ``Ks``."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
            dtype=self.world_to_cam.dtype,
            device=self.world_to_cam.device,
        )

    def to(self, device=None, dtype=None) -> OrthoCamera:
        return OrthoCamera(
            self.fx, self.fy, self.cx, self.cy, self.world_to_cam.to(device=device, dtype=dtype)
        )

    @classmethod
    def bev(
        cls, grid: BEVGrid | None = None, height: float = 3.0, dtype=torch.float32, device=None
    ) -> OrthoCamera:
        """The top-down camera whose image is exactly a BEV tensor ``[rows, cols]`` of ``grid``.

        It sits at ego ``(0, 0, height)`` looking down (``bev_camera_ego_to_cam``), with
        ``fx = fy = 1 / res`` and ``(cx, cy) = (y_max / res, x_max / res)``, so that ego
        ``(x, y)`` lands at ``u = col = (y_max - y) / res`` and ``v = row = (x_max - x) / res``
        (``u = 100 - 2 y``, ``v = 100 - 2 x`` for the default grid). Render it with
        ``width = grid.n_y`` and ``height = grid.n_x``. A point at ego height ``z`` has depth
        ``height - z``; points above the camera are culled.
        """
        grid = BEVGrid() if grid is None else grid
        res = grid.resolution
        world_to_cam = torch.as_tensor(bev_camera_ego_to_cam(height), dtype=dtype, device=device)
        return cls(
            fx=1.0 / res,
            fy=1.0 / res,
            cx=grid.y_bounds[1] / res,
            cy=grid.x_bounds[1] / res,
            world_to_cam=world_to_cam,
        )


Camera = PinholeCamera | OrthoCamera
