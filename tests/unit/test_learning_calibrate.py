"""Per-class score calibration (arcell.learning.calibrate): thresholds of the best F on training frames,
the monotone map that puts each class's threshold at 0.5, the detector applying it, and the small-object
weight of the heatmap loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arcell.learning import calibrate
from arcell.learning import models as M
from arcell.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from arcell.learning.eval import metrics_from_predictions
from arcell.learning.infer import Detector
from arcell.learning.train import save_untrained


def _frames(rng, n, tp_scores, fp_scores, cls=0):
    """n frames with one object of class ``cls`` each: a right box scored from tp_scores (None: missed) and
    a wrong box elsewhere scored from fp_scores."""
    preds, gts = [], []
    for i in range(n):
        x = float(rng.uniform(0, 200))
        gt = {"boxes": np.array([[x, 10.0, x + 30.0, 50.0]]), "labels": np.array([cls])}
        dets = []
        if tp_scores[i] is not None:
            dets.append({"class_index": cls, "score": tp_scores[i], "bbox": [x + 1, 11.0, x + 31.0, 50.0]})
        dets.append({"class_index": cls, "score": fp_scores[i], "bbox": [x, 150.0, x + 30.0, 190.0]})
        preds.append(dets)
        gts.append(gt)
    return preds, gts


def test_thresholds_sit_in_the_gap_between_wrong_and_right_scores():
    rng = np.random.default_rng(0)
    n = 40
    tp = list(rng.uniform(0.30, 0.45, n))  # found where it is, under-confident
    fp = list(rng.uniform(0.05, 0.20, n))
    preds, gts = _frames(rng, n, tp, fp)
    th, rep = calibrate.learn_thresholds(preds, gts, num_classes=2)
    # every threshold in (max fp, min tp] gives F = 1: the middle of that plateau (grid of 0.01)
    lo, hi = max(fp), min(tp)
    assert lo < th[0] <= hi and th[0] == pytest.approx((np.ceil(lo * 100) / 100 + np.floor(hi * 100) / 100) / 2,
                                                        abs=0.011)
    assert rep[0]["f"] == 1.0 and rep[0]["f_at_default"] == 0.0 and rep[0]["instances"] == n
    # a class with too few instances keeps the default
    assert th[1] == 0.5 and rep[1]["instances"] == 0


def test_counts_from_one_matching_equal_the_eval_at_each_threshold():
    """learn_thresholds counts every threshold from one greedy matching; the eval matches only the
    detections above the threshold. The F they give must agree, with missed objects and duplicates."""
    rng = np.random.default_rng(1)
    n = 60
    tp = [None if rng.random() < 0.2 else float(rng.uniform(0.1, 0.95)) for _ in range(n)]
    fp = list(rng.uniform(0.1, 0.7, n))
    preds, gts = _frames(rng, n, tp, fp)
    for dets, gt in zip(preds, gts):  # a duplicate of the right box: at most one of the two is a hit
        if rng.random() < 0.5:
            x0, y0, x1, y1 = gt["boxes"][0]
            dets.append({"class_index": 0, "score": float(rng.uniform(0.1, 0.9)), "bbox": [x0, y0 + 2, x1, y1]})
    for t in (0.15, 0.33, 0.5, 0.72):
        _, rep = calibrate.learn_thresholds(preds, gts, 1, grid=(t,), min_instances=1)
        m = metrics_from_predictions([[{**d, "azimuth_bin": -1} for d in p] for p in preds],
                                     [{**g, "azimuth": np.full(1, np.nan), "position": np.full((1, 2), np.nan)}
                                      for g in gts], ["a"], score_threshold=t)
        assert rep[0]["f"] == pytest.approx(m["per_class"]["a"]["f"])


def test_the_map_puts_each_threshold_at_one_half_and_keeps_the_order():
    th = [0.3, 0.5, 0.7]
    s = np.linspace(0, 1, 101)
    for c, t in enumerate(th):
        out = calibrate.apply(s, np.full(s.shape, c), th)
        assert out[0] == 0.0 and out[-1] == pytest.approx(1.0)
        assert np.all(np.diff(out) > 0)  # strictly monotone: ranking (and COCO AP) unchanged within a class
        assert calibrate.apply(np.array([t]), np.array([c]), th)[0] == pytest.approx(0.5)
    assert np.array_equal(calibrate.apply(s, np.zeros(s.shape, int), None), s)
    # the lowest raw score that reaches a calibrated score, over the classes
    for q in (0.01, 0.5, 0.8):
        raw = calibrate.raw_threshold(q, th)
        assert calibrate.apply(np.array([raw]), np.array([0]), th)[0] == pytest.approx(q)
        assert all(calibrate.apply(np.array([raw]), np.array([c]), th)[0] <= q + 1e-12 for c in range(3))
    assert calibrate.raw_threshold(0.5, None) == 0.5
    for bad in ([0.5, 0.5], [0.0, 0.5, 0.5], [0.5, 1.0, 0.5]):
        with pytest.raises(ValueError):
            calibrate.check_thresholds(bad, 3)


def test_detector_applies_the_checkpoint_thresholds(tmp_path):
    classes = ["PB-A", "C-A", "C-B"]
    path = save_untrained(tmp_path / "u.pt", classes, width=4, orientation_width=4)
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    plain = Detector.load(path).detect(img, score_threshold=0.0, orientation_min_score=2.0)
    assert plain and all(d["raw_score"] == d["score"] for d in plain)
    ck = load_checkpoint(path)
    th = [0.2, 0.5, 0.9]
    save_checkpoint(tmp_path / "c.pt", {**{k: v for k, v in ck.items() if k != "format"}, "score_thresholds": th})
    det = Detector.load(tmp_path / "c.pt")
    assert det.score_thresholds == th
    cal = det.detect(img, score_threshold=0.0, orientation_min_score=2.0)
    assert sorted(d["raw_score"] for d in cal) == pytest.approx(sorted(d["score"] for d in plain))
    for d in cal:
        assert d["score"] == pytest.approx(calibrate.apply(np.array([d["raw_score"]]), np.array([d["class_index"]]),
                                                           th)[0])
    assert [d["score"] for d in cal] == sorted((d["score"] for d in cal), reverse=True)
    q = float(np.median([d["score"] for d in cal]))
    kept = det.detect(img, score_threshold=q, orientation_min_score=2.0)
    assert kept and all(d["score"] >= q for d in kept)
    assert len(kept) == sum(d["score"] >= q for d in cal)
    save_checkpoint(tmp_path / "bad.pt", {**{k: v for k, v in ck.items() if k != "format"},
                                          "score_thresholds": [0.5, 0.5]})
    with pytest.raises(CheckpointError, match="score_thresholds"):
        Detector.load(tmp_path / "bad.pt")


def test_small_objects_weigh_more_in_the_heatmap_loss():
    small = [12.0, 12.0, 40.0, 40.0]  # 28 px: 7 cells, weight 12 / 7
    large = [100.0, 100.0, 200.0, 200.0]  # 25 cells: weight 1
    boxes, labels = [np.array([small, large])], [np.array([0, 1])]
    t1 = M.gaussian_targets(boxes, labels, 2)
    assert torch.all(t1["pos_weight"] == 1.0)
    t = M.gaussian_targets(boxes, labels, 2, small_weight=2.0)
    w = t["pos_weight"][0, 0][t["mask"][0, 0] > 0]
    assert sorted(w.tolist()) == pytest.approx([1.0, 12.0 / 7.0])
    assert M.gaussian_targets(boxes, labels, 2, small_weight=1.5)["pos_weight"].max() == pytest.approx(1.5)
    # a net that is wrong at both centres: only the positive term changes, by the small object's weight
    out = {"hm": torch.zeros(1, 2, 75, 75), "wh": t["wh"], "off": t["off"]}
    base = {k: v for k, v in t.items() if k != "pos_weight"}
    l_plain, _ = M.centernet_loss(out, base)
    l_same, _ = M.centernet_loss(out, t1)
    l_w, _ = M.centernet_loss(out, t)
    assert float(l_same) == pytest.approx(float(l_plain))
    pos_term = -np.log(0.5) * 0.5 ** 2 / 2  # p = 0.5 at each of the 2 centres, normalised by 2 objects
    # the losses are fp32 sums of ~11000 negative cells: their difference carries a few ulps of the total
    ulps = 8 * float(np.finfo(np.float32).eps) * float(l_plain)
    assert float(l_w - l_plain) == pytest.approx(pos_term * (12.0 / 7.0 - 1.0), abs=ulps)


def test_cli_calibrate_writes_thresholds_and_refuses_bad_input(tmp_path, monkeypatch, capsys):
    from arcell.cli.main import main

    monkeypatch.chdir(tmp_path)  # the training-light scenes are cached under ./runs/sim_sets
    ck = save_untrained(tmp_path / "u.pt", ["PB-A", "C-B"], width=4, orientation_width=4)
    assert main(["calibrate", str(tmp_path / "none.pt")]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert main(["calibrate", str(ck), "--frames", "0"]) == 2
    assert main(["calibrate", str(ck), "--frames", "4", "-o", str(tmp_path / "c.pt")]) == 0
    out = load_checkpoint(tmp_path / "c.pt")
    # 4 scenes hold fewer than min_instances of each class: both keep the default
    assert out["score_thresholds"] == [0.5, 0.5] and out["calibration"]["frames"] == 4
    assert Detector.load(tmp_path / "c.pt").score_thresholds == [0.5, 0.5]
    assert "score_thresholds" not in load_checkpoint(ck)  # -o leaves the original as it was
    # an untrained detector matches no box: the position regressor stays the checkpoint's, and says so
    assert out["position_fit"]["source"] == "truth" and "matched" in out["position_fit"]["why"]


class _BiasedDetector:
    """Finds every object, with its box's right edge 4 px short and its bottom 2 px long (a box bias a
    short training leaves), the class index kept."""

    classes = ["PB-A", "C-B"]
    position_image_size = None

    def __init__(self, frames):
        self.truth = {id(f["rgb"]): f for f in frames}

    def detect(self, rgb, score_threshold=0.5, orientation_min_score=0.0):
        f = self.truth[id(rgb)]
        return [{"class_index": int(c), "score": 0.9, "bbox": [b[0], b[1], b[2] - 4.0, b[3] + 2.0]}
                for b, c in zip(f["boxes"], f["labels"])]


def _position(boxes):
    """A table position that is an exact second-order function of the true box (Eq 2.4's order-2 form)."""
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    return np.stack([2.0 * cx - 300.0 + 0.002 * cx * cy, -1.5 * cy + 200.0 + 0.001 * cx ** 2], 1)


def test_position_refit_on_the_detectors_boxes_removes_their_bias():
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(40):
        n = 3
        xy = rng.uniform(20, 260, (n, 2))
        wh = rng.uniform(20, 60, (n, 2))
        boxes = np.concatenate([xy, xy + wh], 1)
        frames.append({"rgb": np.zeros((240, 320, 3), np.uint8), "boxes": boxes,
                       "labels": np.array([0, 1, 0]), "position": _position(boxes)})
    frames[0]["position"][0] = np.nan  # an unannotated position is not a target
    det = _BiasedDetector(frames)
    truth_fit = M.PositionRegressor().fit(np.concatenate([f["boxes"] for f in frames[1:]]),
                                          ["PB-A", "C-B", "PB-A"] * 39,
                                          np.concatenate([f["position"] for f in frames[1:]]))
    reg, rep = calibrate.fit_position(det, frames)
    assert rep["source"] == "detections" and rep["rows"] == 119 and rep["residual_mm_mean"] < 1e-6
    pred = np.concatenate([np.array([d["bbox"] for d in det.detect(f["rgb"])]) for f in frames])
    labels = ["PB-A", "C-B", "PB-A"] * 40
    want = np.concatenate([_position(f["boxes"]) for f in frames])
    # the fit on true boxes carries the box bias into the position: the centre is 2 px left, 1 px low,
    # so about 4 mm in x; the refit on the detector's boxes maps them exactly (an affine change of box)
    assert np.hypot(*(truth_fit.predict(pred, labels) - want).T).mean() > 3.0
    assert np.hypot(*(reg.predict(pred, labels) - want).T).max() < 1e-6
    # too few matches: no refit, and the reason
    reg2, rep2 = calibrate.fit_position(det, frames[:5])
    assert reg2 is None and rep2["source"] == "truth" and "only 14 detections matched" in rep2["why"]  # 15 boxes, one without a position
