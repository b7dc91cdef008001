"""``setting=pon``: the run config, a short training run and its evaluation, checked by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevkit.config import ConfigError, build_config, build_model_from_dict, config_fingerprint, pon_split_name
from bevkit.data.pon import PON_CLASSES, PONGrid
from bevkit.data.pon_dataset import PONDataset
from bevkit.data.synthetic import SYNTHETIC_VERSION
from bevkit.eval.evaluate import evaluate_checkpoint
from bevkit.eval.results import PON_ENTRY, class_task, validate_result
from bevkit.eval.tables import pon_mean_iou
from bevkit.train.trainer import Trainer
from tests.tiny_run import TINY_BASE


def test_the_setting_brings_pons_grid_input_splits_and_task():
    cpu, paper = build_config(["setting=pon"]), build_config(["setting=pon", "preset=paper"])
    assert cpu.data.grid == PONGrid().as_bev_grid() and cpu.data.grid.shape == (196, 200)
    assert cpu.data.protocol.input_size == (240, 320) and paper.data.protocol.input_size == (600, 800)
    assert (cpu.tasks, cpu.data.train_split, cpu.data.val_split) == (["pon"], "pon_train", "pon_val")
    assert cpu.data.augment is False
    # The user's overrides still come last.
    assert build_config(["setting=pon", "data.protocol.input_size=[96,128]"]).data.protocol.input_size == (
        96,
        128,
    )


def test_the_setting_changes_the_fingerprint_and_refuses_mixed_tasks():
    surround = build_config(["data.grid.x_bounds=[0.875,49.875]"])
    assert config_fingerprint(build_config(["setting=pon"])) != config_fingerprint(surround)
    with pytest.raises(ConfigError, match="task=vehicle with setting=pon"):
        build_config(["setting=pon", "task=vehicle"])
    with pytest.raises(ConfigError, match="task=pon with setting=surround"):
        build_config(["task=pon"])
    with pytest.raises(ConfigError, match="unknown setting 'mono'"):
        build_config(["setting=mono"])


def test_pons_split_names_stand_for_a_synthetic_worlds_own_splits():
    assert pon_split_name("pon_train", SYNTHETIC_VERSION) == "train"
    assert pon_split_name("pon_val", SYNTHETIC_VERSION) == "val"
    assert pon_split_name("pon_val", "v1.0-trainval") == "pon_val"
    assert pon_split_name("val", SYNTHETIC_VERSION) == "val"


def _pon_overrides(world, out, *extra):
    base = [o for o in TINY_BASE if not o.startswith(("data.grid", "data.protocol.input_size"))]
    return [
        "transform=lss",
        "setting=pon",
        f"data.root={world}",
        *base,
        "data.protocol.input_size=[96,128]",
        "data.batch_size=2",
        "data.max_train_samples=4",
        "data.max_val_samples=6",
        "model.backbone.init=random",
        "train.epochs=6",
        "train.schedule=constant",
        "train.lr=3e-3",
        "train.log_every=1",
        f"train.out_dir={out}",
        *extra,
    ]


@pytest.fixture(scope="module")
def pon_run(tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("pon_run")
    cfg = build_config(_pon_overrides(tiny_world, out / "run"))
    result = Trainer(cfg, log=lambda m: None).fit()
    evaluation = evaluate_checkpoint(
        result.checkpoints["train"], results_dir=out / "results", runs=1, measure_memory=False, progress=False
    )
    return tiny_world, result, evaluation


def _hand_counts(world, evaluation, thresholds) -> dict[float, np.ndarray]:
    """``{threshold: [14, 3] (tp, fp, fn)}`` of the checkpoint over the val items, counted in numpy."""
    from bevkit.data.pon_dataset import collate_pon

    ckpt = torch.load(evaluation.result["checkpoint"]["path"], weights_only=True)
    model = build_model_from_dict(ckpt["config"])
    model.load_state_dict(ckpt["model"])
    model.eval()
    ds = PONDataset(world, SYNTHETIC_VERSION, "val", input_size=(96, 128), max_samples=6)
    counts = {t: np.zeros((len(PON_CLASSES), 3), np.int64) for t in thresholds}
    for i in range(len(ds)):
        batch = collate_pon([ds[i]])
        with torch.no_grad():
            prob = torch.sigmoid(model(batch).preds["classes"]["seg"])[0].numpy()
        truth, valid = batch.classes.labels[0].numpy(), batch.classes.valid[0].numpy()
        for t in thresholds:
            pred = prob > t
            for k in range(len(PON_CLASSES)):
                p, g = pred[k][valid], truth[k][valid]
                counts[t][k] += [(p & g).sum(), (p & ~g).sum(), (~p & g).sum()]
    return counts


def test_a_pon_run_trains_evaluates_and_records_every_class(pon_run):
    world, result, evaluation = pon_run
    r = validate_result(evaluation.result)
    assert r["setting"] == "pon" and r["tasks"] == [class_task(c) for c in PON_CLASSES]
    assert r["input_size"] == [96, 128] and r["dataset"]["num_samples"] == 6
    hand = _hand_counts(world, evaluation, (0.3, 0.5))
    assert hand[0.5][:, 1:].sum() > 0  # cells were counted: the comparison below has something to compare
    for t, key in ((0.3, "iou@0.3"), (0.5, "iou@0.5")):
        for k, c in enumerate(PON_CLASSES):
            got = r["counts"][class_task(c)][PON_ENTRY][key]
            assert [got["tp"], got["fp"], got["fn"]] == hand[t][k].tolist(), (t, c)
    for k, c in enumerate(PON_CLASSES):
        tp, fp, fn = hand[0.5][k]
        want = tp / (tp + fp + fn) if tp + fp + fn else None
        assert r["iou"][class_task(c)][PON_ENTRY]["iou@0.5"] == want, c
    # The trainer's validation saw the same samples through the same model.
    tp, fp, fn = hand[0.5][PON_CLASSES.index("walkway")]
    assert result.metrics["train"]["pon"]["walkway"] == pytest.approx(tp / (tp + fp + fn), abs=1e-12)
    mean = pon_mean_iou(r)
    assert mean is None or 0.0 <= mean <= 1.0


def test_the_trainer_lowers_pons_balanced_bce(pon_run):
    """Four train items, twelve steps from a random backbone: the multi-class loss falls."""
    import csv

    _, result, _ = pon_run
    with open(result.run_dir / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["split"] == "train" and r["name"] == "multiclass"]
    losses = [float(r["value"]) for r in rows]
    assert len(losses) == 12
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3, losses


def test_a_pon_evaluation_keeps_a_preview_of_its_classes_and_draws_it(pon_run, tmp_path):
    from bevkit.data.pon_dataset import collate_pon
    from bevkit.eval.plots import load_preview, plot_class_predictions

    world, _, evaluation = pon_run
    preview = load_preview(evaluation.preview)
    assert evaluation.result["preview"] == evaluation.preview.name
    assert preview["tasks"] == list(PON_CLASSES) and preview["images"].shape[:2] == (3, 1)
    # The first three val items, in order, through the checkpoint's model, by hand.
    ckpt = torch.load(evaluation.result["checkpoint"]["path"], weights_only=True)
    model = build_model_from_dict(ckpt["config"])
    model.load_state_dict(ckpt["model"])
    model.eval()
    ds = PONDataset(world, SYNTHETIC_VERSION, "val", input_size=(96, 128), max_samples=6)
    for i in range(3):
        batch = collate_pon([ds[i]])
        assert preview["sample_tokens"][i] == f"{ds[i]['sample_token']}/{ds[i]['camera']}"
        with torch.no_grad():
            prob = torch.sigmoid(model(batch).preds["classes"]["seg"])[0].numpy()
        for k, c in enumerate(PON_CLASSES):
            assert np.array_equal(preview["targets"][c]["seg"][i], batch.classes.labels[0, k].numpy() > 0.5)
            assert np.array_equal(preview["targets"][c]["valid"][i], batch.classes.valid[0].numpy() > 0.5)
            # 8-bit probabilities: within half a step of 1/255.
            assert np.abs(preview["probs"][c][i] - prob[k]).max() <= 0.5 / 255 + 1e-6, c
    out = plot_class_predictions([("a", preview), ("b", preview)], tmp_path / "p.png", max_samples=2)
    assert out.stat().st_size > 10_000
    other = {**preview, "sample_tokens": preview["sample_tokens"][::-1]}
    with pytest.raises(ValueError, match="show different samples"):
        plot_class_predictions([("a", preview), ("b", other)], tmp_path / "q.png")
