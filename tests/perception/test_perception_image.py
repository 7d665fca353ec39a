"""The shared image stage (resize, grey, Gaussian-mixture segmentation), HOG and the
colour histogram; invalid frames give reasons, never crashes or NaN."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rtdom.perception.config import PerceptionConfig
from rtdom.perception.image import ColorHistFeature, HogFeature, ImagePreparer
from rtdom.perception.segmentation import BackgroundGmmSegmenter, ColourGmmSegmenter
from rtdom.perception.spec import build_feature_set
from rtdom.perception.synthetic import SyntheticScene, default_wrinkles, render


def _work(mask: np.ndarray) -> np.ndarray:
    return cv2.resize(mask, (320, 240), interpolation=cv2.INTER_NEAREST) > 0


def test_colour_gmm_segments_the_cloth() -> None:
    rgb, _, mask = render(SyntheticScene(wrinkles=default_wrinkles(), seed=0))
    seg = ColourGmmSegmenter(components=3, levels=32)
    assert "not fitted" in seg.not_ready()
    seg.fit(rgb, mask)
    assert seg.not_ready() == ""
    # A different frame: the cloth moved and the noise is new.
    rgb2, _, mask2 = render(SyntheticScene(wrinkles=default_wrinkles(), shift_px=(30, -20), seed=7))
    prep = ImagePreparer(segmenter=seg)
    image, why = prep.prepare(rgb2)
    assert image is not None, why
    agree = np.mean((image.mask > 0) == _work(mask2))
    assert agree > 0.99
    # Background grey is zeroed, object grey kept.
    assert np.all(image.grey[image.mask == 0] == 0.0)
    assert image.grey[image.mask > 0].mean() > 0.3


def test_background_gmm_learns_the_empty_scene() -> None:
    seg = BackgroundGmmSegmenter(min_background_frames=5)
    prep = ImagePreparer(segmenter=seg)
    empty = SyntheticScene(cloth_corners_px=((0, 0), (1, 0), (1, 1), (0, 1)), noise=2.0)
    r = build_feature_set(PerceptionConfig(), ["how"], segmenter=seg).extract(rgb=render(empty)[0])
    assert not r.valid and "empty-scene frames" in r.reason
    for k in range(5):
        prep.learn_background(render(SyntheticScene(**{**empty.__dict__, "seed": k}))[0])
    rgb, _, mask = render(SyntheticScene(wrinkles=default_wrinkles(), seed=9))
    image, why = prep.prepare(rgb)
    assert image is not None, why
    assert np.mean((image.mask > 0) == _work(mask)) > 0.98
    # Frozen model (learning rate 0): the same still object stays foreground.
    for _ in range(3):
        image, _ = prep.prepare(rgb)
    assert image is not None and np.mean((image.mask > 0) == _work(mask)) > 0.98


def test_unusable_frames_are_invalid_with_reasons() -> None:
    fs = build_feature_set(PerceptionConfig(), ["how", "hog", "color_hist"])
    cases = {
        "shape": np.zeros((240, 320, 3), np.uint8),
        "uint8": np.zeros((480, 640, 3), np.float32),
        "empty": np.zeros((0, 0, 3), np.uint8),
        "numpy": [[1, 2, 3]],
    }
    for what, frame in cases.items():
        r = fs.extract(rgb=frame)  # type: ignore[arg-type]
        assert not r.valid and r.values is None and what in r.reason, (what, r.reason)
    assert "no camera frame" in fs.extract().reason


def test_all_background_frame_is_invalid() -> None:
    rgb, _, mask = render(SyntheticScene(wrinkles=default_wrinkles()))
    seg = ColourGmmSegmenter()
    seg.fit(rgb, mask)
    fs = build_feature_set(PerceptionConfig(), ["how", "hog"], segmenter=seg)
    table_only = render(SyntheticScene(cloth_corners_px=((0, 0), (1, 0), (1, 1), (0, 1))))[0]
    r = fs.extract(rgb=table_only)
    assert not r.valid and r.reason.startswith("all background")
    assert fs.extract(rgb=rgb).valid


def test_hog_dimension_and_orientation_bins() -> None:
    hog = HogFeature()
    assert hog.dim == 7 * 5 * 4 * 9 == 1260
    prep = ImagePreparer()
    y = np.arange(480)[:, None].repeat(640, axis=1)
    horizontal = np.where((y // 12) % 2 == 0, 40, 210).astype(np.uint8)  # gradients along y
    image, _ = prep.prepare(np.repeat(horizontal[:, :, None], 3, axis=2))
    assert image is not None
    v = hog(image).values.reshape(-1, 9)
    assert np.argmax(v.sum(axis=0)) == 4  # 90° gradients: bin centred on 90° (4 of 9 × 20°)
    x = np.arange(640)[None, :].repeat(480, axis=0)
    vertical = np.where((x // 12) % 2 == 0, 40, 210).astype(np.uint8)  # gradients along x
    image, _ = prep.prepare(np.repeat(vertical[:, :, None], 3, axis=2))
    assert image is not None
    h = hog(image).values.reshape(-1, 9).sum(axis=0)
    assert set(np.argsort(h)[-2:].tolist()) == {0, 8}  # 0° sits between the first and last bins
    with pytest.raises(ValueError, match="cell_px"):
        HogFeature(cell_px=70)


def test_color_histogram_counts_the_objects_colours() -> None:
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, :] = (20, 200, 20)  # background: green
    rgb[100:200, 100:300] = (230, 20, 20)  # object: half red
    rgb[200:300, 100:300] = (20, 20, 230)  # and half blue
    noise = np.random.default_rng(0).integers(-3, 4, rgb.shape)
    rgb = np.clip(rgb.astype(np.int64) + noise, 0, 255).astype(np.uint8)
    mask = np.zeros((480, 640), np.uint8)
    mask[100:300, 100:300] = 255
    seg = ColourGmmSegmenter(components=2)
    seg.fit(rgb, mask)
    image, why = ImagePreparer(segmenter=seg).prepare(rgb)
    assert image is not None, why
    f = ColorHistFeature(bins=8)
    v = f(image).values
    assert f.dim == 512 and v.sum() == pytest.approx(1.0)
    red = (230 // 32) * 64 + (20 // 32) * 8 + 20 // 32
    blue = (20 // 32) * 64 + (20 // 32) * 8 + 230 // 32
    assert v[red] == pytest.approx(0.5, abs=0.01)
    assert v[blue] == pytest.approx(0.5, abs=0.01)


def test_how_plus_hog_is_the_concatenation() -> None:
    cfg = PerceptionConfig()
    rgb = render(SyntheticScene(wrinkles=default_wrinkles()))[0]
    both = build_feature_set(cfg, ["how", "hog"]).extract(rgb=rgb)
    how = build_feature_set(cfg, ["how"]).extract(rgb=rgb)
    hog = build_feature_set(cfg, ["hog"]).extract(rgb=rgb)
    assert both.values.shape == (2028,)
    np.testing.assert_array_equal(both.values, np.concatenate([how.values, hog.values]))
