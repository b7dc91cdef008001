"""The ``bevkit`` command: argument parsing only; the work happens in the library.

    bevkit train transform=splat2bev [KEY=VALUE ...]
    bevkit eval checkpoint=PATH [KEY=VALUE ...]
    bevkit compare --tasks vehicle,ped,lane [--transforms lss,simplebev,splat2bev] [--reported]
    bevkit compare --ablation splat2bev
    bevkit compare --setting pon [--transforms lss,simplebev,splat2bev] [--reported]
    bevkit data synth --out DIR --scenes N --samples M --seed S
    bevkit data show --out FILE.png [data.root=DIR ...]
    bevkit transforms list [--check]
    bevkit pretrain [--quiet] backbone|teacher|all [KEY=VALUE ...]

Errors caused by the user's input (:class:`bevkit.errors.BevkitError`) are printed as one line
(``bevkit: error: ...``) with exit code 2; set ``BEVKIT_DEBUG=1`` to see the traceback. Every other
exception is a bug and keeps its traceback. ``-q`` shows only warnings, ``-v`` debug messages.
"""

from __future__ import annotations

import argparse
import os
import sys

from bevkit.errors import BevkitError
from bevkit.log import configure_logging, one_line

__all__ = ["main"]


def _user_error(exc: BaseException) -> bool:
    # BevkitError messages are written for the user; a missing file named on the command line too.
    return isinstance(exc, (BevkitError, FileNotFoundError))


def _cmd_train(args) -> int:
    from bevkit.config import build_config

    cfg = build_config(args.overrides)
    if args.cfg:
        from bevkit.config import config_to_yaml

        print(config_to_yaml(cfg), end="")
        return 0
    from bevkit.train.trainer import train

    result = train(cfg)
    if int(os.environ.get("RANK", "0")) == 0:
        print(
            f"bevkit train: {cfg.transform_name} on {cfg.task}: {result.steps} steps in "
            f"{result.seconds / 60:.1f} min; run dir {result.run_dir}"
        )
        for stage, metrics in result.metrics.items():
            if metrics:
                ious = ", ".join(f"{task} IoU@0.5 {100 * m['iou@0.5']:.1f}" for task, m in metrics.items())
                print(f"  after stage {stage}: {ious}")
            if result.reports.get(stage):
                shown = ", ".join(f"{k} {v:.3g}" for k, v in result.reports[stage].items())
                print(f"  report after {stage}: {shown}")
        if result.session:
            from bevkit.eval.cost import reference_text

            print(
                f"  machine speed before and after: {reference_text(result.session['reference_before'])}, "
                f"{reference_text(result.session['reference_after'])}"
            )
        if result.notes:  # the transform warned about them once when it was built
            print(f"  run notes: {result.run_dir / 'notes.json'}")
        for stage, path in result.checkpoints.items():
            print(f"  checkpoint {stage}: {path}")
    return 0


def _cmd_eval(args) -> int:
    from bevkit.eval.evaluate import evaluate_checkpoint

    evaluation = evaluate_checkpoint(
        None,
        args.overrides,
        results_dir=args.results_dir,
        warmup=args.warmup,
        runs=args.runs,
        measure_memory=not args.no_memory,
        preview_samples=args.preview_samples,
        progress=not args.quiet,
    )
    result = evaluation.result
    print(f"bevkit eval: {result['transform']} -> {evaluation.path}")
    for task, by_vis in result["iou"].items():
        cells = ", ".join(f"{vis} IoU@0.5 {_percent(m['iou@0.5'])}" for vis, m in by_vis.items())
        print(f"  {task}: {cells}")
    if result.get("setting") == "pon":
        from bevkit.eval.tables import pon_mean_iou

        print(f"  mean over the table's 11 classes: IoU@0.5 {_percent(pon_mean_iou(result))}")
    latency = result.get("latency_ms")
    if latency is not None:
        print(f"  latency {float(latency):.1f} ms (median, batch 1) on {result.get('device')}")
    return 0


def _percent(value) -> str:
    """An IoU fraction as a percentage, or ``n/a`` where it is undefined (no positive, no predicted cell)."""
    return "n/a" if value is None else f"{100 * value:.1f}"


def _cmd_compare(args) -> int:
    from bevkit.compare import run_compare

    result = run_compare(
        tasks=args.tasks,
        transforms=args.transforms,
        sizes=args.sizes,
        setting=args.setting,
        preset=args.preset,
        epochs=args.epochs,
        max_steps_per_epoch=args.max_steps_per_epoch,
        overrides=args.overrides,
        seeds=args.seeds,
        budget=args.budget,
        threshold_rule=args.threshold_rule,
        label=args.label,
        ablation=args.ablation,
        per_task=args.per_task,
        include=args.include,
        results_dir=args.results_dir,
        runs_dir=args.runs_dir,
        out_dir=args.out,
        reported=args.reported,
        allow_mixed_protocols=args.allow_mixed_protocols,
        retrain=args.retrain,
        retime=args.retime,
        warmup=args.warmup,
        runs=args.runs,
        measure_memory=not args.no_memory,
        preview_samples=args.preview_samples,
        pictures=not args.no_pictures,
        progress=not args.quiet,
        keep_going=args.keep_going,
    )
    print(result.terminal)
    for kind, path in result.files.items():
        print(f"  {kind}: {path}")
    print(f"bevkit compare: {len(result.runs)} runs in {result.seconds / 60:.1f} min")
    return 0


def _cmd_data_synth(args) -> int:
    from bevkit.data.synthetic import generate_world

    out = generate_world(
        args.out,
        num_scenes=args.scenes,
        samples_per_scene=args.samples,
        seed=args.seed,
        image_width=args.width,
        image_height=args.height,
        overwrite=args.overwrite,
        val_fraction=args.val_fraction,
        workers=args.workers,
        progress=not args.quiet,
    )
    print(f"bevkit data synth: wrote {args.scenes} scenes x {args.samples} samples to {out}")
    return 0


def _cmd_data_show(args) -> int:
    from bevkit.config import build_config, build_dataset, resolve_data_root
    from bevkit.data.visualize import draw_sample
    from bevkit.errors import UserInputError

    cfg = build_config(args.overrides)
    root, version = resolve_data_root(cfg)
    split = args.split or cfg.data.val_split
    dataset = build_dataset(cfg, split, train=False, root=root, version=version)
    if not 0 <= args.index < len(dataset):
        raise UserInputError(
            f"--index {args.index} is outside the {len(dataset)} samples of split {split!r}; "
            f"give --index 0..{len(dataset) - 1}"
        )
    if cfg.setting == "pon":
        from bevkit.data.pon_visualize import draw_pon_sample

        out = draw_pon_sample(dataset[args.index], args.out, cfg.data.grid)
    else:
        out = draw_sample(dataset[args.index], dataset.protocol, args.out, grid=dataset.grid)
    print(f"bevkit data show: wrote {out}")
    return 0


def _cmd_pretrain(args) -> int:
    from bevkit.config import build_config, build_standin

    overrides = list(args.overrides)
    if args.kind != "backbone" and not any(o.split("=", 1)[0].strip() == "transform" for o in overrides):
        overrides.insert(0, "transform=splat2bev")  # the transform whose teacher it is
    cfg = build_config(overrides)
    for kind in ("backbone", "teacher") if args.kind == "all" else (args.kind,):
        built = build_standin(cfg, kind, progress=not args.quiet)
        print(f"bevkit pretrain: {kind}: {built.path} ({built.label}, {built.description})")
    return 0


def _cmd_transforms_list(args) -> int:
    from bevkit.transforms.registry import available_transforms, check_transforms

    infos = available_transforms()
    status = {}
    if args.check:
        status = {name: (ok, err) for name, ok, err in check_transforms()}
    width = max([len(i.name) for i in infos] + [4])
    owidth = max([len(i.origin) for i in infos] + [6])
    print(f"{'name':<{width}}  {'origin':<{owidth}}  description")
    for info in infos:
        line = f"{info.name:<{width}}  {info.origin:<{owidth}}  {info.description}"
        if args.check:
            ok, err = status[info.name]
            line += "  [ok]" if ok else f"  [FAILED: {err}]"
        print(line)
    if args.check and not all(ok for ok, _ in status.values()):
        return 1
    return 0


_TRAIN_EPILOG = """\
config groups (KEY=VALUE; see every key and its value with `bevkit train --cfg [overrides]`):
  transform=NAME        the view transform (bevkit transforms list); transform.KEY its own settings
  preset=cpu|paper      the shared budget, applied under your overrides (default cpu)
  task=vehicle,ped,lane the BEV tasks, one head each
  data.*                data root and version, splits, batch size, workers, reference depth
  data.protocol.*       the evaluation protocol: classes, visibility, lane width, input size, ...
  data.grid.*           the BEV grid: bounds and resolution
  model.backbone.*      the shared image backbone and neck: name, weights, init, out_channels, stride
  model.bev_encoder.*   the shared BEV encoder: width
  model.heads.*         the per-task heads: hidden_channels
  loss.*                weights of the focal, centerness and offset terms
  train.*               optimiser, schedule, epochs, device, checkpoints, logging, resume

examples:
  bevkit train transform=splat2bev
  bevkit train transform=lss train.epochs=1 train.max_steps_per_epoch=20   # a smoke run of the whole loop
  bevkit train --cfg transform=simplebev preset=paper
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bevkit", description="Benchmark BEV view transforms on nuScenes.")
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument(
        "-q",
        "--quiet-log",
        dest="verbosity",
        action="store_const",
        const=-1,
        default=0,
        help="show only warnings and errors",
    )
    verbosity.add_argument(
        "-v", "--verbose", dest="verbosity", action="store_const", const=1, help="show debug messages"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    for add in (_add_train, _add_eval, _add_compare, _add_data, _add_transforms, _add_pretrain):
        add(sub)
    return parser


def _add_train(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a transform: bevkit train transform=NAME [KEY=VALUE ...]",
        description="Train a view transform. Every setting is a KEY=VALUE override of the typed config.",
        epilog=_TRAIN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--cfg",
        action="store_true",
        help="print the fully resolved config (every key, the transform's section included) and exit",
    )
    p.add_argument(
        "overrides", nargs="*", help="config overrides, e.g. transform=lss task=vehicle train.epochs=2"
    )
    p.set_defaults(func=_cmd_train)


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint: bevkit eval checkpoint=PATH [KEY=VALUE ...]")
    p.add_argument(
        "overrides",
        nargs="*",
        help="checkpoint=PATH, then data.* / task= / data.protocol.min_visibility=1 overrides",
    )
    p.add_argument("--results-dir", default="results", help="where the result JSON is written")
    _add_latency_passes(p)
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurement")
    _add_preview_samples(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_eval)


def _int_at_least(minimum: int):
    """An argparse type: a whole number >= ``minimum``, else argparse's one-line usage error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be {minimum} or more, got {value}")
        return value

    return parse


def _add_latency_passes(p) -> None:
    p.add_argument(
        "--warmup", type=_int_at_least(0), default=3, metavar="N", help="untimed batch-1 passes first"
    )
    p.add_argument(
        "--runs",
        type=_int_at_least(1),
        default=10,
        metavar="N",
        help="timed batch-1 passes (latency: median)",
    )


def _add_preview_samples(p) -> None:
    # A preview is about 0.85 MB per result; 0 keeps re-evaluations that are committed small.
    p.add_argument(
        "--preview-samples",
        type=_int_at_least(0),
        default=3,
        metavar="N",
        help="validation samples kept next to each result for the prediction pictures (0 = none)",
    )


def _add_compare(sub) -> None:
    p = sub.add_parser("compare", help="train-or-reuse, evaluate, print the paper's tables")
    p.add_argument(
        "--setting",
        default="surround",
        choices=["surround", "pon"],
        help="surround (six cameras; the paper's vehicle/ped/lane tables) or pon (PON's monocular "
        "multi-class table)",
    )
    p.add_argument("--tasks", default=None, help="e.g. vehicle,ped,lane (default: vehicle,pedestrian,lane)")
    p.add_argument("--transforms", default="lss,simplebev,splat2bev", help="registered names or plugins")
    p.add_argument(
        "--sizes", default=None, help="input sizes, e.g. 224x480,448x800 (default 224x480; pon: 240x320)"
    )
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="the shared training setup")
    p.add_argument("--epochs", type=int, default=None, help="override the preset's epochs")
    p.add_argument("--max-steps-per-epoch", type=int, default=None)
    p.add_argument(
        "--seeds", type=int, default=1, help="runs per row (train.seed=0..N-1); cells show mean ± sample std"
    )
    p.add_argument(
        "--budget",
        default="steps",
        metavar="steps|time=MIN",
        help="equal optimisation steps (default), or equal training time of MIN minutes on this machine",
    )
    p.add_argument(
        "--threshold-rule",
        default="fixed",
        choices=["fixed", "best-val"],
        help="IoU at 0.5 (default), or the best of 0.4/0.45/0.5 on val (GaussianLSS's rule)",
    )
    p.add_argument(
        "--label",
        default=None,
        metavar="TEXT",
        help="name the rows 'TRANSFORM (TEXT)' (default: the transform and its transform.* overrides)",
    )
    p.add_argument("--ablation", default=None, metavar="TRANSFORM", help="run TRANSFORM's ablations instead")
    p.add_argument("--per-task", action="store_true", help="one model per task, not one multi-head")
    p.add_argument("--include", nargs="*", default=(), help="extra result JSON files to show as rows")
    p.add_argument(
        "--results-dir",
        default="results",
        help="result JSONs, looked up and written (committed tables: docs/results/runs)",
    )
    p.add_argument("--runs-dir", default="runs/compare")
    p.add_argument("--out", default=None, help="folder for tables and pictures")
    p.add_argument("--reported", action="store_true", help="add the published numbers as a labelled block")
    p.add_argument(
        "--allow-mixed-protocols",
        action="store_true",
        help="footnote, instead of refusing, results of different protocols in one column",
    )
    p.add_argument("--retrain", action="store_true", help="train and evaluate again even if a result exists")
    p.add_argument(
        "--retime",
        action="store_true",
        help="with --budget time=MIN: time every row's warm-up again now, replacing the kept timings",
    )
    _add_latency_passes(p)
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurement")
    p.add_argument("--no-pictures", action="store_true")
    _add_preview_samples(p)
    p.add_argument("--keep-going", action="store_true", help="show a failed run as '-' and go on")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("overrides", nargs="*", help="KEY=VALUE items applied to every run")
    p.set_defaults(func=_cmd_compare)


def _add_data(sub) -> None:
    data = sub.add_parser("data", help="the synthetic world and data pictures").add_subparsers(
        dest="data_command", required=True
    )
    p = data.add_parser("synth", help="write a synthetic world in the nuScenes format")
    p.add_argument("--out", required=True, help="the data root to create")
    p.add_argument("--scenes", type=int, default=24)
    p.add_argument("--samples", type=int, default=10, help="keyframes per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=800, help="camera image width in pixels")
    p.add_argument("--height", type=int, default=450, help="camera image height in pixels")
    p.add_argument("--val-fraction", type=float, default=0.25, help="share of scenes in the val split")
    p.add_argument("--workers", type=int, default=None, help="processes rendering scenes (default: CPUs)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing world at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_data_synth)
    p = data.add_parser("show", help="draw one sample: the 6 cameras and the BEV targets")
    p.add_argument("--out", required=True, help="the PNG file to write")
    p.add_argument("--split", default=None, help="split to draw from (default: data.val_split)")
    p.add_argument("--index", type=int, default=0, help="sample index within the split")
    p.add_argument("overrides", nargs="*", help="data overrides, e.g. data.root=DIR task=vehicle,lane")
    p.set_defaults(func=_cmd_data_show)


def _add_pretrain(sub) -> None:
    p = sub.add_parser(
        "pretrain",
        help="build the synthetic stand-ins for ImageNet / DINOv2 weights (docs/pretraining.md)",
        description="Pre-train a stand-in on the run's pretraining world, or find it in the cache. "
        "Runs build them on first use; this builds them ahead.",
    )
    p.add_argument(
        "kind",
        choices=["backbone", "teacher", "all"],
        help="backbone: model.backbone's; teacher: the transform's ViT (default transform=splat2bev)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "overrides", nargs="*", help="run config overrides, e.g. data.root=DIR model.backbone.name=tiny"
    )
    p.set_defaults(func=_cmd_pretrain)


def _add_transforms(sub) -> None:
    tr = sub.add_parser("transforms", help="registered view transforms").add_subparsers(
        dest="transforms_command", required=True
    )
    p = tr.add_parser("list", help="list transforms without importing them")
    p.add_argument("--check", action="store_true", help="import each transform and report failures")
    p.set_defaults(func=_cmd_transforms_list)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.verbosity)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("bevkit: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - turn the user's input errors into one line
        if os.environ.get("BEVKIT_DEBUG") or not _user_error(exc):
            raise
        print(f"bevkit: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
