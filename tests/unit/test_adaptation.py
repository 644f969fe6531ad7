"""Domain-adaptation kernels (dissertation §2.4.2-2.4.3) on synthetic images with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcell.perception import adaptation as da


def _scene(rng, h=120, w=160, backdrop=(30, 200, 40), obj=(200, 60, 50)):
    """A green-screen image with a disc object, plus its true region."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = backdrop
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    region = np.zeros((h, w), np.uint8)
    cv2.circle(region, (w // 2, h // 2), 25, 1, -1)
    img[region > 0] = obj
    return img, region.astype(bool)


def test_chroma_key_and_region():
    rng = np.random.default_rng(0)
    img, truth = _scene(rng)
    approx = cv2.dilate(truth.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0  # a looser primitive
    region = da.object_region(img, approx)
    iou = (region & truth).sum() / (region | truth).sum()
    assert iou > 0.98


def test_trimap_and_alpha():
    rng = np.random.default_rng(1)
    img, truth = _scene(rng)
    tri = da.trimap(truth, band_px=4)
    assert set(np.unique(tri)) == {0, 128, 255}
    alpha = da.alpha_matte(img, tri)
    assert alpha.min() >= 0 and alpha.max() <= 1
    assert np.all(alpha[tri == 255] == 1) and np.all(alpha[tri == 0] == 0)
    # inside the unknown band the matte follows the true edge
    band = tri == 128
    assert np.mean((alpha[band] > 0.5) == truth[band]) > 0.9


def test_blend_puts_object_on_background():
    rng = np.random.default_rng(2)
    img, truth = _scene(rng)
    bg = np.full_like(img, 90)
    out = da.blend(img, truth.astype(np.float32), bg)
    assert np.all(out[~truth] == 90)
    assert np.array_equal(out[truth], img[truth])


def test_histogram_matching_reaches_reference():
    rng = np.random.default_rng(3)
    src = rng.integers(0, 120, (80, 80, 3)).astype(np.uint8)
    ref = np.clip(rng.normal(170, 20, (60, 60, 3)), 0, 255).astype(np.uint8)
    matched = da.histogram_match(src, ref)
    assert da.bhattacharyya(matched, ref) < 0.5 * da.bhattacharyya(src, ref)
    assert da.emd(matched, ref) < 0.1 * da.emd(src, ref)
    assert abs(matched.mean() - ref.mean()) < 3


def test_metrics_identity_and_range():
    rng = np.random.default_rng(4)
    a = rng.integers(0, 256, (50, 50, 3)).astype(np.uint8)
    assert da.emd(a, a) == pytest.approx(0, abs=1e-9)
    assert da.bhattacharyya(a, a) == pytest.approx(0, abs=1e-6)
    black, white = np.zeros_like(a), np.full_like(a, 255)
    assert da.bhattacharyya(black, white) == pytest.approx(1.0)
    assert da.emd(black, white) == pytest.approx(1.0, abs=1e-2)


def test_bhattacharyya_matches_opencv():
    rng = np.random.default_rng(5)
    a = rng.integers(0, 200, (40, 40, 3)).astype(np.uint8)
    b = rng.integers(50, 256, (40, 40, 3)).astype(np.uint8)
    ours = da.bhattacharyya(a, b)
    ha, hb = da.rgb_histograms(a).astype(np.float32), da.rgb_histograms(b).astype(np.float32)
    cv = np.mean([cv2.compareHist(ha[c], hb[c], cv2.HISTCMP_BHATTACHARYYA) for c in range(3)])
    assert ours == pytest.approx(cv, abs=1e-3)


def test_color_transform_recovers_affine_map():
    rng = np.random.default_rng(6)
    A = np.array([[0.9, 0.05, 0.0, 10], [0.0, 1.1, 0.0, -5], [0.02, 0.0, 0.8, 20]])
    src = rng.uniform(20, 200, (24, 3))
    tgt = src @ A[:, :3].T + A[:, 3]
    assert np.allclose(da.fit_color_transform(src, tgt), A, atol=1e-6)
    with pytest.raises(ValueError):
        da.fit_color_transform(src[:3], tgt[:3])


def test_scaling_about_bottom_centre():
    img = np.zeros((100, 100), np.uint8)
    img[40:60, 45:55] = 255
    out = da.scale_about(img, 0.5, (50, 60), cv2.INTER_NEAREST)
    ys, xs = np.nonzero(out)
    assert ys.max() == 59 and 49 <= xs.mean() <= 50.5 and (ys.max() - ys.min() + 1) == 10
    assert da.scale_factor(0.5, 1.0) == 0.5


def test_seamless_clone_and_clahe_shapes():
    rng = np.random.default_rng(7)
    img, truth = _scene(rng)
    bg = np.full_like(img, 120)
    sc = da.seamless_clone(img, truth, bg)
    assert sc.shape == img.shape and sc.dtype == np.uint8
    eq = da.clahe(img)
    assert eq.shape == img.shape


def test_adapt_image_methods_reduce_distance_to_work_scene():
    """BS+HM+EQ brings the object box closer to a work-scene crop than the original (Table 2.9)."""
    rng = np.random.default_rng(8)
    img, truth = _scene(rng)
    work_bg = np.clip(rng.normal(100, 10, img.shape), 0, 255).astype(np.uint8)
    crop = np.clip(rng.normal((150, 90, 80), 15, (40, 40, 3)), 0, 255).astype(np.uint8)
    scene = da.WorkScene(background=work_bg, object_crop=crop,
                         chart_source=rng.uniform(0, 255, (24, 3)), chart_target=rng.uniform(0, 255, (24, 3)))
    ys, xs = np.nonzero(truth)
    bbox = (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    x, y, w, h = bbox

    def box(a):
        return a[y:y + h, x:x + w]

    bd = {}
    for m in da.METHODS:
        out = da.adapt_image(img, truth, bbox, m, scene, rng=np.random.default_rng(0))
        assert out.shape == img.shape
        bd[m] = da.bhattacharyya(box(out), crop)
    assert bd["BS+HM+EQ"] < 0.6 * bd["Original"]
    assert bd["BS+HM"] < bd["Original"]
    with pytest.raises(ValueError):
        da.adapt_image(img, truth, bbox, "Magic", scene)
