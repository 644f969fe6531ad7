"""Detector learning core: box geometry, CenterNet targets/decoding, Eq 2.4, checkpoints, a tiny training
run on a small generated COCO fixture, evaluation and the train/eval CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from arcell.learning import models as M
from arcell.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from arcell.learning.infer import Detector, DetectorParams, detections_payload
from arcell.learning.train import TrainConfig, save_untrained, train

CLASSES = ["PB-A", "C-A", "P-B"]


@pytest.fixture(scope="module")
def fixture_set(tmp_path_factory):
    """8 small synthetic scenes (160 x 120) of three objects, written as a COCO set."""
    from arcell.learning.synth import SceneConfig, write_coco

    root = tmp_path_factory.mktemp("synth")
    cfg = SceneConfig(width=160, height=120, min_objects=1, max_objects=3, distractors=1, classes=tuple(CLASSES),
                      min_visible_px=10)
    return write_coco(root, 8, seed=3, config=cfg).parent


@pytest.fixture(scope="module")
def tiny_ckpt(fixture_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("ck") / "tiny.pt"
    cfg = TrainConfig(minutes=0, max_steps=3, batch=2, width=4, orientation_width=4, orientation_batch=4,
                      device="cpu", threads=1, seed=5)
    summary = train(fixture_set, out, cfg)
    return out, summary


# ----------------------------------------------------------------------------- geometry
def test_box_iou_and_nms():
    a = np.array([[0, 0, 10, 10], [5, 5, 15, 15]], float)
    iou = M.box_iou(a, a)
    assert np.allclose(np.diag(iou), 1.0)
    assert iou[0, 1] == pytest.approx(25 / 175)
    assert M.box_iou(np.zeros((0, 4)), a).shape == (0, 2)
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    keep = M.nms(boxes, np.array([0.9, 0.8, 0.7]), 0.5)
    assert keep.tolist() == [0, 2]
    # other classes are not suppressed by each other
    keep = M.batched_nms(boxes, np.array([0.9, 0.8, 0.7]), np.array([0, 1, 0]), 0.5)
    assert sorted(keep.tolist()) == [0, 1, 2]
    with pytest.raises(ValueError):
        M.nms(boxes, np.array([1.0]), 0.5)


def test_targets_decode_round_trip():
    boxes = [np.array([[40.0, 60.0, 100.0, 120.0], [180.0, 30.0, 220.0, 90.0]])]
    labels = [np.array([0, 2])]
    t = M.gaussian_targets(boxes, labels, 3)
    r = 75  # ceil(300 / 4)
    assert t["hm"].shape == (1, 3, r, r) and t["mask"].sum() == 2
    # a "perfect" network output: logits of the target heatmap, sizes and offsets at the centres
    hm = torch.logit(t["hm"].clamp(1e-4, 1 - 1e-4))
    out = {"hm": hm, "wh": t["wh"], "off": t["off"]}
    (d,) = M.decode(out, score_threshold=0.5)
    order = np.argsort(d["classes"])
    assert d["classes"][order].tolist() == [0, 2]
    assert np.allclose(d["boxes"][order], boxes[0], atol=1e-3)
    loss, parts = M.centernet_loss(out, t)
    assert torch.isfinite(loss) and parts["wh"] == pytest.approx(0.0) and parts["off"] == pytest.approx(0.0)


def test_azimuth_bins_and_crops():
    assert M.azimuth_bin(0.0) == 0 and M.azimuth_bin(22.4) == 0 and M.azimuth_bin(22.6) == 1
    assert M.azimuth_bin(-10.0) == 0 and M.azimuth_bin(350.0) == 0 and M.azimuth_bin(180.0) == 4
    assert M.azimuth_bin(np.array([45.0, 90.0, 337.4])).tolist() == [1, 2, 7]
    img = np.zeros((100, 200, 3), np.uint8)
    img[20:40, 50:130] = 255
    c = M.crop_square(img, [50, 20, 130, 40], 128)
    assert c.shape == (128, 128, 3)
    assert c[64, 64].tolist() == [255, 255, 255] and c[2, 64].tolist() == [0, 0, 0]  # letterboxed
    # a box hanging over the border still gives a full crop
    assert M.crop_square(img, [-30, -30, 10, 10], 64).shape == (64, 64, 3)


def test_orientation_net_and_centernet_shapes():
    net = M.CenterNet(2, M.DetectorConfig(width=4, head=8)).eval()
    out = net(torch.zeros(1, 3, 300, 300))
    assert out["hm"].shape == (1, 2, 75, 75) and out["wh"].shape == (1, 2, 75, 75)
    ori = M.OrientationNet(2, width=4).eval()
    logits = ori(torch.zeros(3, 3, 128, 128), torch.tensor([0, 1, 1]))
    assert logits.shape == (3, M.N_FINE)
    probs = ori.class_probs(logits)
    assert probs.shape == (3, 8) and torch.allclose(probs.sum(1), torch.ones(3))
    # each fine bin's centre belongs to the azimuth class azimuth_bin names; targets peak at the true azimuth
    centres = np.arange(M.N_FINE) * 360.0 / M.N_FINE
    assert ori.fine_to_class.tolist() == M.azimuth_bin(centres).tolist()
    t = ori.soft_targets(np.array([0.0, 100.0, 359.0]))
    assert torch.allclose(t.sum(1), torch.ones(3)) and t.argmax(1).tolist() == [0, 11, 0]
    assert t[0, 1] == pytest.approx(t[0, -1])  # circular
    # a plain 8-way head (checkpoints from before the fine bins) reads out unchanged
    plain = M.OrientationNet(2, width=4, fine_bins=8).eval()
    lg = plain(torch.zeros(1, 3, 128, 128), torch.tensor([0]))
    assert torch.allclose(plain.class_probs(lg), torch.softmax(lg, 1))
    with pytest.raises(ValueError):
        M.OrientationNet(2, fine_bins=16)  # two fine bins per class would straddle the class boundaries
    with pytest.raises(ValueError):
        M.CenterNet(0)


def test_position_regressor_recovers_a_linear_map():
    rng = np.random.default_rng(0)
    boxes = rng.uniform(0, 200, (60, 2))
    boxes = np.hstack([boxes, boxes + rng.uniform(10, 40, (60, 2))])
    X = M.position_features(boxes)
    A = np.array([[1.5, -0.2], [0.1, 2.0], [0.3, 0.0], [0.0, -0.4], [-100.0, 50.0]])
    Y = X @ A
    labels = ["a"] * 30 + ["b"] * 30
    reg = M.PositionRegressor(order=1).fit(boxes, labels, Y)
    assert np.allclose(reg.predict(boxes, labels), Y, atol=1e-6)
    back = M.PositionRegressor.from_dict(json.loads(json.dumps(reg.to_dict())))
    assert np.allclose(back.predict(boxes[:3], ["zzz"] * 3), Y[:3], atol=1e-6)  # unknown label: global fit
    with pytest.raises(RuntimeError):
        M.PositionRegressor().predict(boxes, labels)
    with pytest.raises(ValueError):
        M.PositionRegressor().fit(boxes[:3], labels[:3], Y[:3])
    with pytest.raises(ValueError):
        M.PositionRegressor(order=3)


def test_second_order_regressor_fits_a_homography_better_than_eq_2_4():
    """A tilted camera: table (x, y) -> image by a homography; order 2 beats the first-order Eq 2.4."""
    rng = np.random.default_rng(1)
    P = rng.uniform(-150, 150, (400, 2))  # table mm
    H = np.array([[1.2, 0.1, 160.0], [0.05, 0.8, 120.0], [0.0, 0.0015, 1.0]])
    q = np.c_[P, np.ones(len(P))] @ H.T
    c = q[:, :2] / q[:, 2:]
    size = 30.0 / q[:, 2:]  # nearer objects look bigger
    boxes = np.hstack([c - size / 2, c + size / 2])
    labels = ["a"] * len(P)
    errs = {}
    for order in (1, 2):
        reg = M.PositionRegressor(order=order).fit(boxes[:300], labels[:300], P[:300])
        errs[order] = np.linalg.norm(reg.predict(boxes[300:], labels[300:]) - P[300:], axis=1).mean()
        back = M.PositionRegressor.from_dict(json.loads(json.dumps(reg.to_dict())))
        assert back.order == order and np.allclose(back.predict(boxes[:5], labels[:5]), reg.predict(boxes[:5], labels[:5]))
    assert errs[2] < 0.3 * errs[1], errs
    assert M.PositionRegressor.from_dict({"coef": {"global": [[0, 0]] * 5}}).order == 1  # old checkpoints


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_errors_are_clear(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"\x80\x02 this is not a torch file")
    with pytest.raises(CheckpointError, match="not readable"):
        Detector.load(bad)
    other = tmp_path / "other.pt"
    torch.save({"hello": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not an arcell.detector/1"):
        Detector.load(other)
    good = save_untrained(tmp_path / "good.pt", CLASSES, width=4, orientation_width=4)
    with pytest.raises(CheckpointError, match="is for classes"):
        Detector.load(good, expected_classes=["PB-B"])
    assert Detector.load(good, expected_classes=CLASSES).classes == CLASSES
    ck = load_checkpoint(good)
    ck["detector"] = {k: v[..., :1] if v.ndim else v for k, v in ck["detector"].items()}
    ck.pop("format")
    save_checkpoint(tmp_path / "misfit.pt", ck)
    with pytest.raises(CheckpointError, match="do not fit"):
        Detector.load(tmp_path / "misfit.pt")
    # a checkpoint from before the fine azimuth bins (plain 8-way head, no orientation_fine_bins) and the
    # crop size (128 px crops, no orientation_crop) still loads
    assert Detector.load(good).orientation.crop_size == TrainConfig().orientation_crop
    old = load_checkpoint(good)
    old.pop("format")
    old.pop("orientation_fine_bins")
    old.pop("orientation_crop")
    old["orientation"] = M.OrientationNet(len(CLASSES), width=4, fine_bins=8).state_dict()
    save_checkpoint(tmp_path / "old.pt", old)
    assert Detector.load(tmp_path / "old.pt").orientation.fine_bins == 8
    assert Detector.load(tmp_path / "old.pt").orientation.crop_size == M.CROP_SIZE == 128
    assert Detector.load(tmp_path / "old.pt").detect(np.zeros((120, 160, 3), np.uint8), score_threshold=0.0)
    old["orientation_fine_bins"] = 12  # not an odd multiple of the 8 classes
    save_checkpoint(tmp_path / "odd.pt", old)
    with pytest.raises(CheckpointError, match="do not fit"):
        Detector.load(tmp_path / "odd.pt")
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="not readable"):
        Detector.load(truncated)


def test_detect_rejects_bad_images(tmp_path):
    det = Detector.load(save_untrained(tmp_path / "u.pt", CLASSES, width=4, orientation_width=4))
    ok = det.detect(np.zeros((120, 160, 3), np.uint8), score_threshold=0.0)
    assert ok and all(d["azimuth_bin"] >= 0 for d in ok)
    # the azimuth classifier can be limited to confident detections (evaluation at a low threshold)
    few = det.detect(np.zeros((120, 160, 3), np.uint8), score_threshold=0.0, orientation_min_score=2.0)
    assert len(few) == len(ok) and all(d["azimuth_bin"] == -1 and d["azimuth_deg"] is None for d in few)
    for bad in (np.zeros((120, 160), np.uint8), np.zeros((120, 160, 3), np.float32),
                np.zeros((120, 160, 4), np.uint8), np.zeros((4, 4, 3), np.uint8), "image"):
        with pytest.raises(ValueError):
            det.detect(bad)


# ----------------------------------------------------------------------------- training, eval, CLI
def test_tiny_training_run_is_deterministic_and_loads(fixture_set, tiny_ckpt, tmp_path):
    path, summary = tiny_ckpt
    assert summary["steps"] == 3 and summary["classes"] == CLASSES
    assert summary["pace"] == []  # a --steps run never adapts to the CPU
    det = Detector.load(path)
    assert det.classes == CLASSES and det.orientation is not None
    assert det.orientation.crop_size == TrainConfig().orientation_crop  # the crop size travels in the checkpoint
    assert det.position.coef  # Eq 2.4 fitted on the fixture's table positions
    # per-class score thresholds learned after the last step (a dataset only: on its own 8 images, too few
    # instances per class to move any class off the default)
    ck = load_checkpoint(path)
    assert ck["calibration"]["frames"] == 8 and ck["calibration"]["source"] == "dataset"
    assert det.score_thresholds == [0.5] * 3 and summary["score_thresholds"] == dict.fromkeys(CLASSES, 0.5)
    dets = det.detect(np.zeros((120, 160, 3), np.uint8), score_threshold=0.0)
    for d in dets:
        assert 0.0 <= d["score"] <= 1.0 and d["label"] in CLASSES and len(d["position_mm"]) == 2
    again = tmp_path / "again.pt"
    train(fixture_set, again, TrainConfig(minutes=0, max_steps=3, batch=2, width=4, orientation_width=4,
                                          orientation_batch=4, device="cpu", threads=1, seed=5))
    h1, h2 = load_checkpoint(path)["history"], load_checkpoint(again)["history"]
    assert [r["loss"] for r in h1] == [r["loss"] for r in h2]


def test_orientation_crops_fill_up_from_more_frames():
    """orientation_frames > 0 draws further frames while the batch's give fewer crops than orientation_batch;
    crops come at orientation_crop px."""
    from arcell.learning.train import _crop_batch

    rng = np.random.default_rng(0)

    def frame(k):
        rgb = np.full((120, 160, 3), 40 * k, np.uint8)
        return {"rgb": rgb, "boxes": np.array([[20.0, 20.0, 60.0, 50.0]]), "labels": np.array([k % 3]),
                "azimuth": np.array([10.0 * k])}

    drawn = []

    def draw():
        drawn.append(frame(len(drawn) + 2))
        return drawn[-1]

    cfg = TrainConfig(minutes=0, max_steps=1, orientation_batch=5, orientation_frames=4, orientation_crop=48)
    crops, labels, az = _crop_batch([frame(0), frame(1)], draw, rng, cfg)
    assert crops.shape == (4, 48, 48, 3) and len(drawn) == 2  # 2 + 2 drawn frames: the frame limit
    assert labels.tolist() == [0, 1, 2, 0] and az.tolist() == [0.0, 10.0, 20.0, 30.0]
    cfg = dataclasses.replace(cfg, orientation_frames=0)
    crops, _, _ = _crop_batch([frame(0), frame(1)], draw, rng, cfg)
    assert crops.shape[0] == 2 and len(drawn) == 2  # the batch's frames only
    cfg = dataclasses.replace(cfg, orientation_batch=2, orientation_frames=9)
    assert _crop_batch([frame(0), frame(1)], draw, rng, cfg)[0].shape[0] == 2 and len(drawn) == 2  # enough
    with pytest.raises(ValueError, match="orientation_crop"):
        TrainConfig(orientation_crop=40)
    with pytest.raises(ValueError):
        TrainConfig(orientation_updates=0)
    with pytest.raises(ValueError, match="crop_size"):
        M.OrientationNet(2, width=4, crop_size=40)
    ori = M.OrientationNet(2, width=4, crop_size=48).eval()
    assert ori(torch.zeros(3, 3, 48, 48), torch.tensor([0, 1, 1])).shape == (3, ori.fine_bins)


def test_sim_source_hands_over_frames_while_the_trainer_is_busy():
    """A 320 x 240 frame is larger than a pipe's buffer: frames rendered while the trainer computes (no
    refresh) must still reach the buffer, not wait one by one for the next refresh."""
    import time

    from arcell.learning.data import SimSource

    with SimSource(CLASSES, workers=1, capacity=64, seed=2, warm=1,
                   scene={"width": 320, "height": 240, "max_objects": 2, "distractors": 0}) as src:
        deadline = time.monotonic() + 60.0
        while src._inbox.qsize() < 6 and time.monotonic() < deadline:
            time.sleep(0.1)  # the trainer is "busy": nothing calls refresh
        n0 = len(src.buffer)
        got = src.refresh()
        assert got >= 6, f"only {got} frames arrived while the consumer was busy"
        assert len(src.buffer) == min(64, n0 + got) and src.fresh == n0 + got
        s = src.sample(np.random.default_rng(0))
        assert s["rgb"].shape == (240, 320, 3) and s["boxes"].shape[1] == 4
        # frames for the score calibration come from outside the replay buffer: never trained on
        n_buf, ids = len(src.buffer), {id(b) for b in src.buffer}
        src.throttle(0)  # take() lifts a throttle
        fresh = src.take(3, timeout=60.0)
        assert len(fresh) == 3 and len(src.buffer) == n_buf and not ids & {id(f) for f in fresh}
        assert src.per_step is None and fresh[0]["rgb"].shape == (240, 320, 3)


def test_train_config_validation():
    with pytest.raises(ValueError):
        TrainConfig(minutes=0, max_steps=0)
    with pytest.raises(ValueError):
        TrainConfig(sim_fraction=2.0)


def test_metrics_perfect_and_missed():
    from arcell.learning.eval import metrics_from_predictions, prf

    assert prf(0, 0, 0) == (0.0, 0.0, 0.0)
    gt = {"boxes": np.array([[0, 0, 10, 10], [20, 20, 40, 40]], float), "labels": np.array([0, 1]),
          "azimuth": np.array([0.0, 90.0]), "position": np.array([[10.0, 20.0], [30.0, 40.0]])}
    perfect = [{"class_index": 0, "label": "a", "score": 0.9, "bbox": [0, 0, 10, 10], "azimuth_bin": 0,
                "position_mm": [11.0, 20.0]},
               {"class_index": 1, "label": "b", "score": 0.8, "bbox": [20, 20, 40, 40], "azimuth_bin": 2,
                "position_mm": [30.0, 40.0]}]
    m = metrics_from_predictions([perfect], [gt], ["a", "b"])
    assert m["mean"]["f"] == pytest.approx(1.0)
    assert m["orientation_accuracy"] == pytest.approx(1.0)
    assert m["position_error_mm"]["mean"] == pytest.approx(0.5)
    missed = metrics_from_predictions([perfect[:1]], [gt], ["a", "b"])
    assert missed["per_class"]["b"]["fn"] == 1 and missed["per_class"]["b"]["f"] == 0.0
    shifted = [{**perfect[0], "bbox": [6, 6, 16, 16]}]  # IoU 16/184 < 0.5: a false positive and a miss
    fp = metrics_from_predictions([shifted], [gt], ["a", "b"])
    assert fp["per_class"]["a"]["fp"] == 1 and fp["per_class"]["a"]["fn"] == 1
    low = [{**perfect[0], "score": 0.3}]
    assert metrics_from_predictions([low], [gt], ["a", "b"])["per_class"]["a"]["tp"] == 0


def test_evaluate_writes_outputs(fixture_set, tiny_ckpt, tmp_path):
    from arcell.learning.data import CocoDataset
    from arcell.learning.eval import evaluate, format_table

    det = Detector.load(tiny_ckpt[0])
    m = evaluate(det, CocoDataset(fixture_set), tmp_path / "ev", max_images=4)
    assert m["images"] == 4 and {"AP", "AP50"} <= set(m["coco"])
    assert (tmp_path / "ev" / "metrics.json").is_file() and (tmp_path / "ev" / "detections.png").is_file()
    assert "PB-A" in format_table(m)


def test_cli_train_eval_and_errors(fixture_set, tiny_ckpt, tmp_path, capsys):
    from arcell.cli.main import main

    out = tmp_path / "cli.pt"
    assert main(["train", str(fixture_set), "-o", str(out), "--steps", "1", "--batch", "2", "--width", "4",
                 "--threads", "1", "--device", "cpu", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 1
    assert main(["eval", str(out), str(fixture_set), "-o", str(tmp_path / "e"), "--max-images", "2"]) == 0
    assert "COCO AP" in capsys.readouterr().out
    assert main(["eval", str(tmp_path / "missing.pt"), str(fixture_set)]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "no_such_set"), "-o", str(out), "--steps", "1", "--quiet"]) == 1
    assert main(["train", str(fixture_set), "--minutes", "0", "--steps", "0", "--quiet"]) == 2


# ----------------------------------------------------------------------------- node parameters + payload
def test_detector_params_and_payload():
    from arcell_msgs_py import detections

    assert DetectorParams(expected_classes=" a, b ,").classes == ["a", "b"]
    assert DetectorParams().classes is None
    for bad in ({"score_threshold": 1.5}, {"device": "tpu"}, {"camera": ""}, {"watch_period_s": 0.0},
                {"min_image_size": 2}):
        with pytest.raises(ValueError):
            DetectorParams(**bad)
    dets = [{"label": "C-A", "score": 0.9, "bbox": [10, 20, 30, 60], "azimuth_bin": 3, "azimuth_deg": 135.0,
             "position_mm": [12.0, -4.0]},
            {"label": "P-B", "score": 1.2, "bbox": [0, 0, 5, 5], "azimuth_bin": -1, "azimuth_deg": None,
             "position_mm": None}]
    data = detections_payload(dets, 3_500_000_000, "overhead_optical", {"frames": 2})
    detections.validate(data)
    assert data["header"]["stamp"] == {"sec": 3, "nanosec": 500_000_000}
    d0, d1 = data["detections"]
    assert d0["bbox"]["center"]["position"] == {"x": 20.0, "y": 40.0} and d0["table_position_mm"] == [12.0, -4.0]
    assert d1["results"][0]["hypothesis"]["score"] == 1.0 and d1["azimuth_bin"] is None


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_both_precision_paths_train(fixture_set, tmp_path, precision):
    """The fp32 path runs everywhere; bf16 autocast is native on AMX / AVX512-BF16 and emulated elsewhere
    (slower, same numbers). Both must train and give a checkpoint that loads, whatever CPU runs the test."""
    from arcell.learning.infer import autocast, native_bf16

    out = tmp_path / f"{precision}.pt"
    cfg = TrainConfig(minutes=0, max_steps=2, batch=2, width=4, orientation_width=4, orientation_batch=4,
                      device="cpu", threads=1, seed=5, precision=precision)
    summary = train(fixture_set, out, cfg)
    assert summary["bf16"] is (precision == "bf16")
    hist = load_checkpoint(out)["history"]
    assert len(hist) == 2 and all(np.isfinite(r["loss"]) for r in hist)
    Detector.load(out).detect(np.zeros((120, 160, 3), np.uint8), score_threshold=0.0)
    ref = tmp_path / "ref.pt"
    train(fixture_set, ref, dataclasses.replace(cfg, precision="fp32"))
    # The first step's loss is taken before any update, on the same batch: bf16 rounds every conv input
    # to 8 significant bits (unit roundoff 2^-9), accumulating in fp32, so through the nets' ~10 layers the
    # loss moves by at most ~10 x 2 x 2^-9 ~ 4 %; 10 % leaves room for the loss's own conditioning.
    assert hist[0]["loss"] == pytest.approx(load_checkpoint(ref)["history"][0]["loss"], rel=0.10)
    _, used = autocast(torch.device("cpu"), "auto")
    assert used is native_bf16(torch.device("cpu"))  # auto takes bf16 only where it is native
