"""``evaluate_checkpoint`` on a checkpoint trained for two steps on the tiny synthetic world."""

import numpy as np
import pytest
import torch

from bevkit.config import build_config, build_model_from_dict, config_to_dict
from bevkit.data import NuScenesBEVDataset
from bevkit.data.batch import collate_samples
from bevkit.eval.calibration import edge_iou
from bevkit.eval.checkpoint import EvalError, config_from_checkpoint, read_checkpoint
from bevkit.eval.cost import measure_latency
from bevkit.eval.evaluate import evaluate_checkpoint
from bevkit.eval.plots import load_preview
from bevkit.eval.results import load_result, result_path
from bevkit.train.trainer import Trainer
from tests.tiny_run import TINY_BASE

TINY = [
    *TINY_BASE,
    "data.batch_size=2",
    "train.epochs=1",
    "train.max_steps_per_epoch=2",
    "task=vehicle,pedestrian,lane",
]


@pytest.fixture(scope="module")
def trained(tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_run")
    cfg = build_config(["transform=lss", f"data.root={tiny_world}", f"train.out_dir={out}", *TINY])
    Trainer(cfg, log=lambda m: None).fit()
    return cfg, out / "checkpoints" / "last.pt"


@pytest.fixture(scope="module")
def evaluation(trained, tmp_path_factory):
    _, ckpt = trained
    results = tmp_path_factory.mktemp("results")
    return evaluate_checkpoint(
        ckpt, results_dir=results, warmup=1, runs=2, measure_memory=True, preview_samples=2, progress=False
    )


@pytest.fixture(scope="module")
def reloaded(trained):
    """The checkpoint's model rebuilt here, the validation samples read here, and the logits of each."""
    cfg, ckpt_path = trained
    ckpt = torch.load(ckpt_path, weights_only=True)
    model = build_model_from_dict(ckpt["config"])
    model.load_state_dict(ckpt["model"])
    model.eval()
    ds = NuScenesBEVDataset(
        root=cfg.data.root,
        version=cfg.data.version,
        split="val",
        protocol=cfg.data.protocol,
        grid=cfg.data.grid,
        tasks=cfg.tasks,
    )
    samples = [ds[i] for i in range(len(ds))]
    with torch.no_grad():
        logits = [model(collate_samples([s])).preds for s in samples]
    return model, samples, logits


def brute_force_counts(samples, logits, task, min_visibility, threshold=0.5):
    """TP/FP/FN with a plain loop over every cell of every sample."""
    tp = fp = fn = 0
    for sample, preds in zip(samples, logits, strict=True):
        prob = 1.0 / (1.0 + np.exp(-preds[task]["seg"][0, 0].numpy().astype(np.float64)))
        seg = sample["targets"][task]["seg"][0].numpy() > 0.5
        vis = sample["targets"][task]["visibility"].numpy()
        for r in range(seg.shape[0]):
            for c in range(seg.shape[1]):
                if 1 <= vis[r, c] < min_visibility:
                    continue  # an object seen too little: neither positive nor negative
                pred = prob[r, c] > threshold
                tp += pred and seg[r, c]
                fp += pred and not seg[r, c]
                fn += (not pred) and seg[r, c]
    return tp, fp, fn


def test_result_file_holds_everything_the_issue_lists(trained, evaluation):
    cfg, ckpt = trained
    r = load_result(evaluation.path)
    assert evaluation.path == result_path(evaluation.path.parent, config_to_dict(cfg), "final")
    assert r["transform"] == "lss" and r["tasks"] == ["vehicle", "pedestrian", "lane"]
    assert set(r["iou"]["vehicle"]) == {"min_vis=1", "min_vis=2"}
    assert r["input_size"] == [96, 160] and r["protocol"]["settings"]["input_size"] == [96, 160]
    assert r["protocol"]["key"] == cfg.data.protocol.key()
    assert (
        r["config"]["settings"]["model"]["bev_encoder"]["width"] == 16
        and len(r["config"]["fingerprint"]) == 12
    )
    assert r["checkpoint"]["tag"] == "final" and r["checkpoint"]["step"] == 2
    assert r["dataset"]["split"] == "val" and r["dataset"]["num_samples"] == 3
    assert r["device"].startswith("cpu (") and r["machine"]["torch"] == torch.__version__
    assert r["code_version"] and r["created"]
    # Parameters against an independent count of the rebuilt model.
    model = build_model_from_dict(read_checkpoint(ckpt)["config"])
    assert r["params"] == sum(p.numel() for p in model.parameters()) == sum(r["params_by_part"].values())
    # CPU peak memory: the weights are resident before the pass, which adds its activations on top.
    assert "error" not in r["memory"], r["memory"]
    weights_mb = r["params"] * 4 / 2**20
    assert r["memory"]["resident_before_mb"] >= 0.9 * weights_mb
    assert r["peak_memory_mb"] >= r["memory"]["resident_before_mb"] > 0
    # Latency is the median of the timed runs.
    assert r["latency"]["runs"] == 2 and r["latency_ms"] == pytest.approx(
        float(np.median(r["latency"]["times_ms"])), rel=1e-3
    )
    assert r["latency"]["batch_size"] == 1 and r["latency"]["cameras"] == 6


def test_iou_equals_a_brute_force_count_under_both_visibility_settings(evaluation, reloaded):
    _, samples, logits = reloaded
    r = evaluation.result
    assert r["dataset"]["samples_hash"] and len(samples) == r["dataset"]["num_samples"] == 3
    for task, vis in (("vehicle", 1), ("vehicle", 2), ("lane", 1)):
        tp, fp, fn = brute_force_counts(samples, logits, task, vis)
        counts = r["counts"][task][f"min_vis={vis}"]["iou@0.5"]
        assert (counts["tp"], counts["fp"], counts["fn"]) == (tp, fp, fn), (task, vis)
        iou = r["iou"][task][f"min_vis={vis}"]["iou@0.5"]
        assert iou == (pytest.approx(tp / (tp + fp + fn)) if tp + fp + fn else None)


def test_best_val_reports_the_best_of_three_thresholds_counted_by_hand(
    trained, evaluation, reloaded, tmp_path
):
    _, ckpt = trained
    _, samples, logits = reloaded
    fixed = evaluation.result
    assert fixed["threshold_rule"]["name"] == "fixed" and fixed["budget"] == {"setting": "steps", "steps": 2}
    ev = evaluate_checkpoint(
        ckpt,
        results_dir=tmp_path,
        threshold_rule="best-val",
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=0,
        progress=False,
    )
    assert ev.path.name == evaluation.path.name.replace(".json", "-best_val.json")
    assert load_result(ev.path)["threshold_rule"]["candidates"] == [0.4, 0.45, 0.5]
    for task, vis in (("vehicle", 1), ("vehicle", 2), ("lane", 1)):
        ious = {}
        for t in (0.4, 0.45, 0.5):
            tp, fp, fn = brute_force_counts(samples, logits, task, vis, threshold=t)
            if tp + fp + fn:
                ious[t] = tp / (tp + fp + fn)
        rule = ev.result["iou"][task][f"min_vis={vis}"]["rule"]
        assert fixed["iou"][task][f"min_vis={vis}"]["rule"]["threshold"] == 0.5
        if not ious:
            assert rule["iou"] is None
            continue
        assert rule["iou"] == pytest.approx(max(ious.values())), (task, vis)
        assert ious[rule["threshold"]] == pytest.approx(max(ious.values()))
    with pytest.raises(EvalError, match="lack \\[0.45\\]"):
        evaluate_checkpoint(ckpt, results_dir=tmp_path, threshold_rule="best-val", thresholds=(0.4, 0.5))


def test_an_evaluation_records_bins_that_agree_with_its_iou_counts(evaluation):
    r = load_result(evaluation.path)
    for task in r["tasks"]:
        for vis in ("min_vis=1", "min_vis=2"):
            bins, counts = r["calibration"][task][vis], r["counts"][task][vis]["iou@0.5"]
            # Every positive cell is in some bin; those at or above 0.5 are the IoU's true positives.
            assert sum(bins["positives"]) == counts["tp"] + counts["fn"]
            assert sum(bins["positives"][10:]) == counts["tp"]
            assert sum(bins["cells"][10:]) == counts["tp"] + counts["fp"]
            by_edge = edge_iou(bins)
            for t in ("0.3", "0.5"):
                assert by_edge[t] == pytest.approx(
                    r["iou"][task][vis]["by_threshold"][f"iou@{t}"], nan_ok=True
                )


def test_preview_holds_targets_and_probabilities(evaluation):
    p = load_preview(evaluation.path.parent / evaluation.result["preview"])
    assert len(p["sample_tokens"]) == 2 and p["images"].shape[:2] == (2, 6) and p["images"].dtype == np.uint8
    assert p["targets"]["vehicle"]["seg"].shape == (2, 100, 100)
    assert 0.0 <= p["probs"]["lane"].min() and p["probs"]["lane"].max() <= 1.0


def test_overrides_change_visibility_settings_and_input_size(trained, tmp_path):
    _, ckpt = trained
    ev = evaluate_checkpoint(
        ckpt,
        [
            "data.protocol.min_visibility=3",
            "data.protocol.input_size=[64,128]",
            "task=vehicle",
            "data.max_val_samples=1",
        ],
        results_dir=tmp_path,
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=0,
        progress=False,
    )
    r = ev.result
    assert r["tasks"] == ["vehicle"] and set(r["iou"]["vehicle"]) == {"min_vis=1", "min_vis=2", "min_vis=3"}
    assert r["input_size"] == [64, 128] and "-64x128-" in ev.path.name and ev.preview is None
    assert r["checkpoint"]["training_protocol"]["input_size"] == [96, 160]
    assert r["dataset"]["num_samples"] == 1


@pytest.mark.slow
def test_a_partial_checkpoint_gets_its_own_tag(trained, tmp_path):
    _, ckpt = trained
    payload = torch.load(ckpt, weights_only=True)
    payload["finished_stage"] = False
    partial = tmp_path / "partial.pt"
    torch.save(payload, partial)
    ev = evaluate_checkpoint(
        partial,
        ["data.max_val_samples=1"],
        results_dir=tmp_path,
        warmup=0,
        runs=1,
        measure_memory=False,
        preview_samples=0,
        progress=False,
    )
    assert ev.result["checkpoint"]["tag"] == "train@2"


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["model.bev_width=32"], "cannot override 'model.bev_width'"),
        (["task=drivable"], "not predicted by this checkpoint"),
        (["data.protocol.min_visibility=7"], "min_visibility must be 1, 2, 3 or 4"),
        (["data.nonsense=1"], "unknown config key 'data.nonsense'"),
    ],
)
def test_bad_overrides_are_one_line_errors(trained, tmp_path, overrides, message):
    _, ckpt = trained
    with pytest.raises((EvalError, ValueError)) as err:
        evaluate_checkpoint(ckpt, overrides, results_dir=tmp_path, progress=False)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert not any(tmp_path.glob("*.json"))


def test_the_result_keeps_the_training_notes_apart_from_the_evaluated_models(trained, tmp_path):
    """What the run noted when it trained (say, gsplat on a GPU) is recorded beside the notes of
    the model as evaluated here; a checkpoint from before the field existed records None."""
    _, ckpt = trained
    saved = torch.load(ckpt, weights_only=True)
    assert saved["notes"] == {}  # LSS notes nothing
    trained_on_gpu = {"rasteriser": "gsplat ('auto' on cuda float32)"}
    older = {k: v for k, v in saved.items() if k != "notes"}
    for name, payload, expected in [
        ("gpu", {**saved, "notes": trained_on_gpu}, trained_on_gpu),
        ("old", older, None),
    ]:
        path = tmp_path / f"{name}.pt"
        torch.save(payload, path)
        r = evaluate_checkpoint(
            path,
            results_dir=tmp_path / name,
            warmup=0,
            runs=1,
            measure_memory=False,
            preview_samples=0,
            progress=False,
        ).result
        assert r["checkpoint"]["training_notes"] == expected
        assert r["transform_notes"] == {}


def test_bad_checkpoints(tmp_path):
    with pytest.raises(EvalError, match="does not exist; give checkpoint="):
        evaluate_checkpoint(tmp_path / "missing.pt", results_dir=tmp_path)
    with pytest.raises(EvalError, match="no checkpoint given"):
        evaluate_checkpoint(None, ["data.root=x"], results_dir=tmp_path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(EvalError, match="could not be read"):
        evaluate_checkpoint(f"{tmp_path / 'junk.pt'}", results_dir=tmp_path)
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(EvalError, match="is not a bevkit checkpoint"):
        evaluate_checkpoint(None, [f"checkpoint={tmp_path / 'other.pt'}"], results_dir=tmp_path)


def test_latency_times_only_the_runs_after_warmup(reloaded):
    model, samples, _ = reloaded
    calls = {"n": 0}
    hook = model.register_forward_pre_hook(lambda *a: calls.__setitem__("n", calls["n"] + 1))
    try:
        lat = measure_latency(model, collate_samples(samples[:1]), warmup=2, runs=3)
    finally:
        hook.remove()
    assert calls["n"] == 5 and len(lat["times_ms"]) == 3 and not model.training
    assert lat["median_ms"] == pytest.approx(sorted(lat["times_ms"])[1], abs=1e-3)


@pytest.mark.parametrize("name", ["lss", "simplebev", "splat2bev"])
def test_a_saved_config_rebuilds_exactly(name):
    saved = config_to_dict(
        build_config(
            [
                f"transform={name}",
                "train.lr=2e-06",
                "data.root=/data/a b,c",
                "train.stages=null",
                "data.protocol.input_size=[448,800]",
            ]
        )
    )
    assert config_to_dict(config_from_checkpoint(saved)) == saved
    again = config_to_dict(config_from_checkpoint(saved, ["data.protocol.min_visibility=1"]))
    assert again["data"]["protocol"]["min_visibility"] == 1 and again["model"] == saved["model"]
