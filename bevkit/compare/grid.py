"""The grid of runs ``bevkit compare`` measures: one :class:`RunSpec` per row, input size and seed.

Every spec of a grid shares the preset, the budget, the data and the user's overrides; only
the transform (or, for ablations, the variant's switches) and the seed differ, so every row is
measured on identical data, backbone, BEV encoder, heads, losses and budget. Seed 0 of a grid is
the run of ``--seeds 1``: the same overrides and run key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from bevkit.config import PON_TASK, build_config, config_to_dict, parse_tasks
from bevkit.data.protocol import STANDARD_INPUT_SIZES, check_tasks
from bevkit.errors import UserInputError

__all__ = [
    "CompareError",
    "RunSpec",
    "AblationVariant",
    "ABLATIONS",
    "DEFAULT_TRANSFORMS",
    "PAPER_SIZES",
    "parse_sizes",
    "parse_names",
    "check_grid_tasks",
    "build_grid",
    "row_label",
    "ablation_grid",
    "check_distinct_rows",
]

DEFAULT_TRANSFORMS = ("lss", "simplebev", "splat2bev")
#: The input sizes of the paper's vehicle table.
PAPER_SIZES = tuple(STANDARD_INPUT_SIZES)
# compare sets these itself, per spec; a user override of them would silently break the grid.
_RESERVED_KEYS = ("transform", "transform_name", "task", "preset", "data.protocol.input_size", "train.budget")
_OPTION_OF = {"train.budget": "--budget", "train.seed": "--seeds"}


class CompareError(UserInputError):
    """Bad input to ``bevkit compare``; the message is one line and says what to do."""


@dataclass(frozen=True)
class RunSpec:
    """One cell of the grid: a training run (or a reused result) and which checkpoint of it to evaluate.

    Attributes:
        transform: registry name.
        input_size: ``(H, W)``.
        tasks: tasks the model is trained and evaluated on.
        overrides: the full ``build_config`` override list of the run.
        label: the table row.
        variant: ablation variant (a key of ``bevkit.eval.tables.ABLATION_VARIANTS``) or None.
        checkpoint: ``"final"`` (the end of the run) or the name of a stage whose finished
            checkpoint is evaluated (``"head"`` for Splat2BEV's "w/o joint").
        seed: ``train.seed`` of the run (an override only with several seeds).
        requires: ``(note, prefix, hint)``: the row differs from the full run only where the full
            run's ``run_notes()[note]`` starts with ``prefix``; otherwise it is skipped, and ``hint``
            says how to make it differ (see :class:`AblationVariant`).
        budget: what the time budget measured for the run (set by :mod:`bevkit.compare.budget`).
    """

    transform: str
    input_size: tuple[int, int]
    tasks: tuple[str, ...]
    overrides: tuple[str, ...]
    label: str
    variant: str | None = None
    checkpoint: str = "final"
    seed: int = 0
    requires: tuple[str, str, str] | None = None
    budget: dict | None = field(default=None, compare=False, hash=False)


@dataclass(frozen=True)
class AblationVariant:
    """An ablation as data: extra overrides, or another checkpoint of the full run.

    ``requires`` names what the switch needs to change anything: ``(note, prefix, hint)`` says the
    row differs from the full run only where the full run's ``run_notes()[note]`` starts with
    ``prefix`` (w/o DINO needs a full run that distils); ``hint`` says how to get there.
    """

    variant: str
    overrides: tuple[str, ...] = ()
    checkpoint: str = "final"
    requires: tuple[str, str, str] | None = None


#: The Splat2BEV paper's ablations as plain switches (see ``docs/evaluation.md``).
ABLATIONS: dict[str, tuple[AblationVariant, ...]] = {
    "splat2bev": (
        AblationVariant("full"),
        AblationVariant(
            "wo_dino",
            ("transform.distill=false",),
            requires=(
                "distillation",
                "on",
                "give transform.teacher_weights=PATH (a DINOv2 ViT-S/14) so that the full run distils",
            ),
        ),
        AblationVariant("wo_3stage", ("train.stages=[pretrain,joint]",)),
        AblationVariant("wo_joint", (), checkpoint="head"),  # the full run's checkpoint after its head stage
        AblationVariant("height_0", ("transform.bev_camera_height=0.0",)),
        AblationVariant("height_3", ("transform.bev_camera_height=3.0",)),  # the default: same run as full
        AblationVariant("height_5", ("transform.bev_camera_height=5.0",)),
    )
}


def parse_names(spec) -> list[str]:
    """``"lss, simplebev"`` or a list -> ``["lss", "simplebev"]`` (order kept, no repeats)."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for item in items:
        item = str(item).strip()
        if item and item not in out:
            out.append(item)
    return out


def parse_sizes(spec) -> list[tuple[int, int]]:
    """``"224x480,448x800"`` -> ``[(224, 480), (448, 800)]``; a bad size is a :class:`CompareError`."""
    if isinstance(spec, str):
        items = parse_names(spec)
    else:
        items = list(spec)
    sizes = []
    for item in items:
        if isinstance(item, str):
            parts = item.lower().split("x")
            if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
                raise CompareError(f"input size {item!r} is not HxW, e.g. 224x480 or 448x800")
            size = (int(parts[0]), int(parts[1]))
        else:
            size = tuple(int(v) for v in item)
        if len(size) != 2 or min(size) < 8:
            raise CompareError(f"input size {item!r} must be HxW with both at least 8, e.g. 224x480")
        if size not in sizes:
            sizes.append(size)
    if not sizes:
        raise CompareError("no input size given; use e.g. --sizes 224x480 or --sizes 224x480,448x800")
    return sizes


def _check_transforms(names: list[str]) -> None:
    from bevkit.transforms.registry import get_transform_class, transform_names

    if not names:
        raise CompareError(f"no transform given; choose from {', '.join(transform_names())}")
    known = set(transform_names())
    for name in names:
        if name not in known:
            get_transform_class(name)  # raises UnknownTransformError with "did you mean" and the list


def _check_overrides(overrides, seeds: int = 1) -> list[str]:
    reserved = (*_RESERVED_KEYS, "train.seed") if seeds > 1 else _RESERVED_KEYS
    out = []
    for item in overrides or ():
        if "=" not in item:
            raise CompareError(f"override {item!r} is not KEY=VALUE (e.g. data.root=/data/nuscenes)")
        key = item.split("=", 1)[0].strip().lstrip("+")
        if key in reserved:
            instead = _OPTION_OF.get(key, "--transforms, --tasks, --preset or --sizes")
            raise CompareError(
                f"compare sets {key}= itself for every run; use {instead} instead of the override"
            )
        out.append(item)
    return out


def _seeds(seeds: int) -> list[tuple[int, tuple[str, ...]]]:
    """``(seed, its override)`` per seed; one seed adds no override, so its run key is today's."""
    if int(seeds) < 1:
        raise CompareError(f"--seeds must be at least 1, got {seeds}")
    if seeds == 1:
        return [(0, ())]
    return [(k, (f"train.seed={k}",)) for k in range(int(seeds))]


def _budget(preset: str, epochs: int | None, max_steps_per_epoch: int | None) -> list[str]:
    items = [f"preset={preset}"]
    if epochs is not None:
        if epochs < 1:
            raise CompareError(f"--epochs must be at least 1, got {epochs}")
        items.append(f"train.epochs={int(epochs)}")
    if max_steps_per_epoch is not None:
        if max_steps_per_epoch < 1:
            raise CompareError(f"--max-steps-per-epoch must be at least 1, got {max_steps_per_epoch}")
        items.append(f"train.max_steps_per_epoch={int(max_steps_per_epoch)}")
    return items


def check_grid_tasks(tasks) -> tuple[str, ...]:
    """``"vehicle,ped"`` -> ``("vehicle", "pedestrian")``; an unknown task raises naming the valid ones.

    ``"pon"`` (PON's multi-class task, ``setting=pon``) stands alone.
    """
    parsed = parse_tasks(tasks if isinstance(tasks, str) else list(tasks))
    if PON_TASK in parsed:
        if parsed != [PON_TASK]:
            raise CompareError(
                f"task {PON_TASK!r} (--setting pon) cannot be mixed with {parsed}; run it alone"
            )
        return (PON_TASK,)
    return check_tasks(parsed)


def build_grid(
    tasks="vehicle,pedestrian,lane",
    transforms=DEFAULT_TRANSFORMS,
    sizes=((224, 480),),
    *,
    preset: str = "cpu",
    epochs: int | None = None,
    max_steps_per_epoch: int | None = None,
    overrides=(),
    per_task: bool = False,
    seeds: int = 1,
    label: str | None = None,
) -> list[RunSpec]:
    """One spec per transform, input size and seed (and per task with ``per_task``), all on one budget.

    By default a transform trains one model with a head per task (one run per size and seed);
    ``per_task=True`` trains a separate model per task, as the papers did. ``seeds`` runs of each
    use ``train.seed=0 .. seeds-1``. A row is named by :func:`row_label`.
    """
    tasks = check_grid_tasks(tasks)
    names = parse_names(transforms)
    _check_transforms(names)
    sizes = parse_sizes(sizes)
    user = _check_overrides(overrides, seeds)
    budget = _budget(preset, epochs, max_steps_per_epoch)
    groups = [(t,) for t in tasks] if per_task else [tasks]
    return [
        RunSpec(
            name,
            (h, w),
            group,
            _run_overrides(name, budget, group, (h, w), user, seed),
            row_label(name, user, label),
            seed=k,
        )
        for name in names
        for h, w in sizes
        for group in groups
        for k, seed in _seeds(seeds)
    ]


def row_label(transform: str, overrides=(), label: str | None = None) -> str:
    """The table row of ``transform``: ``"splat2bev (LABEL)"``, else its ``transform.*`` overrides.

    A row trained with a changed transform setting must not read as the transform's defaults in a
    pasted table: ``transform.loss_gaussian_depth=1`` makes the row
    ``"splat2bev [loss_gaussian_depth=1]"``. A path value is shortened to its file name. Other
    overrides (the trunk, the budget, the data) apply to every row alike; each result's config
    records them.
    """
    if label is not None:
        if not str(label).strip():
            raise CompareError(
                "--label is empty; give the text that names these rows, e.g. --label 'depth term'"
            )
        return f"{transform} ({str(label).strip()})"
    changed = []
    for item in overrides:
        key, value = (part.strip() for part in str(item).split("=", 1))
        key = key.lstrip("+")
        if key.startswith("transform."):
            changed.append(f"{key.removeprefix('transform.')}={os.path.basename(value.rstrip('/')) or value}")
    return f"{transform} [{', '.join(changed)}]" if changed else transform


def _run_overrides(
    transform: str, budget: list[str], tasks, size, user: list[str], extra=()
) -> tuple[str, ...]:
    """The ``build_config`` overrides of one run: compare's items first, then the user's and the variant's."""
    h, w = size
    task = f"task={','.join(tasks)}"
    return (
        f"transform={transform}",
        *budget,
        task,
        f"data.protocol.input_size=[{h},{w}]",
        # Validation at stage ends only: compare evaluates every run afterwards, and validating each
        # epoch costs minutes of a CPU run without changing its weights (the run key hashes it as 1).
        "train.val_every=0",
        *_explicit_init(user),
        *user,
        *extra,
    )


def _explicit_init(user: list[str]) -> tuple[str, ...]:
    """``model.backbone.init=synthetic`` where ``auto`` means it: on the default demo world.

    The run key hashes ``init`` only when it is not ``auto``; spelled out, a run on the synthetic
    stand-in never reuses a result measured from a random backbone before the stand-in existed.
    """
    keys = {item.split("=", 1)[0].strip().lstrip("+") for item in user}
    if os.environ.get("BEVKIT_DATA_ROOT") or keys & {
        "data.root",
        "model.backbone.init",
        "model.backbone.weights",
        "model.backbone_weights",
    }:
        return ()
    return ("model.backbone.init=synthetic",)


def ablation_grid(
    transform: str = "splat2bev",
    tasks="vehicle,pedestrian,lane",
    size=(224, 480),
    *,
    preset: str = "cpu",
    epochs: int | None = None,
    max_steps_per_epoch: int | None = None,
    overrides=(),
    seeds: int = 1,
) -> list[RunSpec]:
    """The paper's ablations of ``transform`` at one input size (see :data:`ABLATIONS`), per seed."""
    if transform not in ABLATIONS:
        raise CompareError(f"no ablations are defined for {transform!r}; known: {', '.join(ABLATIONS)}")
    _check_transforms([transform])
    tasks = check_grid_tasks(tasks)
    ((h, w),) = parse_sizes([size])
    user = _check_overrides(overrides, seeds)
    budget = _budget(preset, epochs, max_steps_per_epoch)
    from bevkit.eval.tables import ABLATION_VARIANTS

    return [
        RunSpec(
            transform,
            (h, w),
            tasks,
            _run_overrides(transform, budget, tasks, (h, w), user, (*seed, *v.overrides)),
            label=ABLATION_VARIANTS[v.variant][1],
            variant=v.variant,
            checkpoint=v.checkpoint,
            seed=k,
            requires=v.requires,
        )
        for v in ABLATIONS[transform]
        for k, seed in _seeds(seeds)
    ]


def check_distinct_rows(specs: list[RunSpec]) -> None:
    """Refuse two rows of one table that would be the same run (same resolved config and checkpoint).

    An ablation row equal to another measures nothing (e.g. a user override that already switches
    the ablated module off); the rows of one table must differ. Seeds of one row differ by seed.
    """
    from bevkit.eval.results import run_key
    from bevkit.eval.tables import ABLATION_VARIANTS

    seen: dict[tuple[str, str], str] = {}
    for spec in specs:
        table = ABLATION_VARIANTS[spec.variant][0] if spec.variant else "comparison"
        key = run_key(config_to_dict(build_config(list(spec.overrides))), spec.checkpoint)
        other = seen.setdefault((table, key), spec.label)
        if other != spec.label:
            raise CompareError(
                f"rows {other!r} and {spec.label!r} of the {table} table are the same run (run key {key}): "
                "their settings resolve to one config; drop the override that makes them equal"
            )
