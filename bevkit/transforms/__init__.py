"""View transforms: the interface, the lazy registry, and the model that composes them.

Importing this package imports no transform: ``lss``, ``simplebev``, ``splat2bev`` and the
plugins load only when :func:`get_transform_class` selects them. ``BEVModel`` and
``build_bev_model`` (which need the timm backbones) load on first access.
"""

from .base import Stage, TransformConfigError, TransformInputs, TransformOutput, ViewTransform
from .registry import (
    BUILTIN_TRANSFORMS,
    DISABLE_AUTOLOAD_ENV,
    ENTRY_POINT_GROUP,
    NotATransformError,
    PluginLoadError,
    PluginWarning,
    TransformCheck,
    TransformInfo,
    TransformRegistryError,
    UnknownTransformError,
    available_transforms,
    check_transforms,
    get_transform_class,
    transform_names,
)

__all__ = [
    "BUILTIN_TRANSFORMS",
    "DISABLE_AUTOLOAD_ENV",
    "ENTRY_POINT_GROUP",
    "BEVModel",
    "BEVModelOutput",
    "NotATransformError",
    "PluginLoadError",
    "PluginWarning",
    "Stage",
    "TransformCheck",
    "TransformConfigError",
    "TransformInfo",
    "TransformInputs",
    "TransformOutput",
    "TransformRegistryError",
    "UnknownTransformError",
    "ViewTransform",
    "available_transforms",
    "build_bev_model",
    "check_transforms",
    "get_transform_class",
    "transform_names",
]

_LAZY = {"BEVModel", "BEVModelOutput", "build_bev_model"}


def __getattr__(name: str):
    # BEVModel pulls in the timm backbones; load it only when asked for.
    if name in _LAZY:
        from . import bev_model

        return getattr(bev_model, name)
    raise AttributeError(f"module 'bevkit.transforms' has no attribute {name!r}")
