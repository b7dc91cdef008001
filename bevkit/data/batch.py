"""The typed batch that flows from the data pipeline to transforms, losses and metrics."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch

from bevkit.geometry import Cameras

__all__ = ["TaskTargets", "ClassTargets", "Batch", "collate_samples", "stack_rigs"]


@dataclass
class TaskTargets:
    """Targets of one BEV task on the grid (rows = front to back, cols = left to right).

    Attributes:
        seg: ``[B, 1, X, Y]`` float {0, 1}, the binary mask.
        visibility: ``[B, X, Y]`` uint8 nuScenes visibility token per cell (0 = no object;
            1..4 as in ``protocol.md``; map layers carry 4 wherever they are set).
        center: ``[B, 1, X, Y]`` float in [0, 1], the centerness target.
        offset: ``[B, 2, X, Y]`` float, the offset target in cells (row, col).
        valid: ``[B, 1, X, Y]`` bool, cells that count for loss and metric under the
            protocol's ``min_visibility`` (False on objects below it).
    """

    seg: torch.Tensor
    visibility: torch.Tensor
    center: torch.Tensor
    offset: torch.Tensor
    valid: torch.Tensor

    def to(self, device) -> TaskTargets:
        return TaskTargets(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


@dataclass
class ClassTargets:
    """Multi-label targets of PON's setting (``bevkit.data.pon``) on the grid.

    Attributes:
        labels: ``[B, K, X, Y]`` bool, one mask per class in the dataset's class order.
        valid: ``[B, X, Y]`` bool, cells that count for every class (in the image, seen by the lidar).
    """

    labels: torch.Tensor
    valid: torch.Tensor

    def to(self, device) -> ClassTargets:
        return ClassTargets(self.labels.to(device), self.valid.to(device))

    def index(self, keep: list[int]) -> ClassTargets:
        return ClassTargets(self.labels[keep], self.valid[keep])


@dataclass
class Batch:
    """A collated batch.

    Attributes:
        images: ``[B, N, 3, H, W]`` float RGB in [0, 1] (not normalised).
        cameras: the rig; ``intrinsics [B, N, 3, 3]`` for ``(H, W)``, ``cam_to_ego [B, N, 4, 4]``.
        ego_pose: ``[B, 4, 4]`` ego-to-global of the keyframe.
        targets: task name -> :class:`TaskTargets`.
        depth: optional ``[B, N, 1, H, W]`` reference z-depth in metres.
        depth_valid: optional ``[B, N, 1, H, W]`` bool.
        sample_tokens: nuScenes sample tokens, one per batch item (in PON's setting, several
            items share one: its cameras are samples of their own; see ``item_keys``).
        classes: PON's multi-class targets (:class:`ClassTargets`), None in the surround setting.
        item_keys: a unique key per item (``"<sample token>/<camera>"`` in PON's setting);
            empty: the sample tokens are unique.
    """

    images: torch.Tensor
    cameras: Cameras
    ego_pose: torch.Tensor
    targets: dict[str, TaskTargets]
    depth: torch.Tensor | None = None
    depth_valid: torch.Tensor | None = None
    sample_tokens: list[str] = field(default_factory=list)
    classes: ClassTargets | None = None
    item_keys: list[str] = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    def to(self, device, non_blocking: bool = False) -> Batch:
        def mv(t):
            return None if t is None else t.to(device, non_blocking=non_blocking)

        return replace(
            self,
            images=mv(self.images),
            cameras=self.cameras.to(device),
            ego_pose=mv(self.ego_pose),
            targets={k: v.to(device) for k, v in self.targets.items()},
            depth=mv(self.depth),
            depth_valid=mv(self.depth_valid),
            classes=None if self.classes is None else self.classes.to(device),
        )

    @property
    def keys(self) -> list[str]:
        """One unique key per item: ``item_keys`` where set, else the sample tokens."""
        return self.item_keys or self.sample_tokens


def stack_rigs(samples: list[dict]) -> tuple[torch.Tensor, Cameras]:
    """``(images [B, N, 3, H, W], Cameras)`` of per-sample ``images``, ``intrinsics`` and ``cam_to_ego``."""
    images = torch.stack([s["images"] for s in samples])
    cameras = Cameras(
        intrinsics=torch.stack([s["intrinsics"] for s in samples]),
        cam_to_ego=torch.stack([s["cam_to_ego"] for s in samples]),
        image_hw=tuple(images.shape[-2:]),
    )
    return images, cameras


def collate_samples(samples: list[dict]) -> Batch:
    """Collate the per-sample dicts of :class:`bevkit.data.NuScenesBEVDataset` into a :class:`Batch`.

    Each sample dict holds ``images [N,3,H,W]``, ``intrinsics [N,3,3]``,
    ``cam_to_ego [N,4,4]``, ``ego_pose [4,4]``, ``targets`` (task -> dict of the
    :class:`TaskTargets` fields without the batch dim), optionally ``depth [N,1,H,W]`` and
    ``depth_valid``, and ``sample_token``.
    """
    if not samples:
        raise ValueError("collate_samples got an empty list")
    images, cameras = stack_rigs(samples)
    targets = {}
    for task in samples[0]["targets"]:
        targets[task] = TaskTargets(
            **{
                f.name: torch.stack([s["targets"][task][f.name] for s in samples])
                for f in fields(TaskTargets)
            }
        )
    depth = depth_valid = None
    if samples[0].get("depth") is not None:
        depth = torch.stack([s["depth"] for s in samples])
        depth_valid = torch.stack([s["depth_valid"] for s in samples])
    return Batch(
        images=images,
        cameras=cameras,
        ego_pose=torch.stack([s["ego_pose"] for s in samples]),
        targets=targets,
        depth=depth,
        depth_valid=depth_valid,
        sample_tokens=[s["sample_token"] for s in samples],
    )
