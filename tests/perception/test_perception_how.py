"""HOW (Histogram of Oriented Wrinkles): the Gabor kernel, the bank's selectivity, the
grid-histogram invariant of the paper's algorithm, dimensions and robustness."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rtdom.perception.how import HowFeature, gabor_kernel, grid_histogram
from rtdom.perception.image import ImagePreparer
from rtdom.perception.synthetic import SyntheticScene, Wrinkle, default_wrinkles, render

SUM_RTOL = 1e-5  # float32 responses summed in float64


def _stripes(lam_px: float, theta_rad: float, w: int = 640, h: int = 480) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    xp = x * math.cos(theta_rad) + y * math.sin(theta_rad)
    g = 0.5 + 0.4 * np.sin(2 * math.pi * xp / lam_px)
    return np.repeat(np.clip(np.rint(255 * g), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def _prepared(rgb: np.ndarray, scale: int = 2):  # type: ignore[no-untyped-def]
    image, why = ImagePreparer(rgb.shape[1], rgb.shape[0], scale).prepare(rgb)
    assert image is not None, why
    return image


def test_kernel_is_the_papers_formula() -> None:
    lam, theta, phi, sigma, gamma = 10.0, 0.7, 0.4, 5.0, 0.5
    k = gabor_kernel(lam, theta, phi, sigma, gamma, half_px=12)
    y, x = 3, -5  # element [h + y, h + x] holds g(x, y)
    xp = x * math.cos(theta) + y * math.sin(theta)
    yp = -x * math.sin(theta) + y * math.cos(theta)
    g = math.exp(-(xp**2 + gamma**2 * yp**2) / (2 * sigma**2)) * math.sin(
        2 * math.pi * xp / lam + phi
    )
    assert k[12 + y, 12 + x] == pytest.approx(g, abs=1e-15)
    # OpenCV's kernel uses cos(… + ψ) and stores g(−x, −y): the same function.
    ref = cv2.getGaborKernel((25, 25), sigma, theta, lam, gamma, phi - math.pi / 2, cv2.CV_64F)
    np.testing.assert_allclose(k, ref[::-1, ::-1], atol=1e-12)


def test_default_dimension_is_768() -> None:
    how = HowFeature()
    assert how.dim == 768
    assert len(how.filters) == 12
    assert how.grid_shapes == ((6, 8), (3, 4), (2, 2))
    assert len(how.layout()) == 768
    r = how(_prepared(render(SyntheticScene(wrinkles=default_wrinkles()))[0]))
    assert r.valid and r.values.shape == (768,) and np.all(np.isfinite(r.values))
    assert HowFeature(grid_cells_px=(160,), orientations=2, wavelengths_px=(8.0,)).dim == 2 * 12


@pytest.mark.parametrize("pyramid", [True, False])
def test_cell_value_is_the_sum_of_the_filtered_image_over_the_cell(pyramid: bool) -> None:
    how = HowFeature(pyramid=pyramid)
    img = _prepared(render(SyntheticScene(wrinkles=default_wrinkles(), seed=4))[0])
    s = how(img).values
    d = how.filtered(img.grey).astype(np.float64)
    h, w = img.grey.shape
    # The paper's loop: pixel (w, h) adds d_i to bin (trunc(w / g), trunc(h / g)).
    ww, hh = np.meshgrid(np.arange(w), np.arange(h))
    expected = []
    for i in range(len(how.filters)):
        for g, (rows, cols) in zip(how.cells_work, how.grid_shapes, strict=True):
            acc = np.zeros((rows, cols))
            np.add.at(acc, (hh // g, ww // g), d[i])
            expected.append(acc.ravel())
    np.testing.assert_allclose(s, np.concatenate(expected), rtol=SUM_RTOL, atol=1e-6)
    # The layout names each entry: check one cell by hand.
    k = 5 * 64 + 48 + 4 + 2  # filter 5, cell size 160 (j = 1), row 1, column 2
    assert how.layout()[k] == (5, 1, 1, 2)
    assert s[k] == pytest.approx(float(d[5, 80:160, 160:240].sum()), rel=SUM_RTOL)


def test_grid_histogram_handles_partial_cells() -> None:
    a = np.arange(2 * 5 * 7, dtype=np.float32).reshape(2, 5, 7)
    g = grid_histogram(a, 3)
    assert g.shape == (2, 2, 3)
    assert g[1, 1, 2] == pytest.approx(float(a[1, 3:5, 6:7].sum()))
    assert g.sum() == pytest.approx(float(a.sum()))


@pytest.mark.parametrize(
    ("lam", "theta_deg"), [(16.0, 45.0), (8.0, 0.0), (32.0, 90.0), (16.0, 135.0)]
)
@pytest.mark.parametrize("response", ["energy", "abs"])
def test_response_peaks_at_the_stripes_wavelength_and_orientation(
    lam: float, theta_deg: float, response: str
) -> None:
    how = HowFeature(response=response)  # type: ignore[arg-type]
    s = how(_prepared(_stripes(lam, math.radians(theta_deg)))).values
    per_filter = s.reshape(len(how.filters), -1)[:, :48].sum(axis=1)  # finest grid
    best = how.filters[int(np.argmax(per_filter))]
    assert best.wavelength_px == lam
    assert math.degrees(best.theta_rad) == pytest.approx(theta_deg)
    # Clearly selective: the runner-up is well below the peak.
    top2 = np.sort(per_filter)[-2:]
    assert top2[0] < 0.6 * top2[1]


def test_energy_measures_the_grating_amplitude() -> None:
    # Kernels are scaled so a grating of amplitude a at the matched (λ, θ) has energy ≈ a,
    # times the attenuation of the area downsampling to the filter's level (box of s px).
    how = HowFeature()
    img = _prepared(_stripes(16.0, 0.0))
    d = how.filtered(img.grey)
    i = next(k for k, f in enumerate(how.filters) if f.wavelength_px == 16.0 and f.theta_rad == 0.0)
    s = how.level_scales[i]
    box = math.sin(math.pi * s / 16.0) / (s * math.sin(math.pi / 16.0))
    centre = d[i, 60:180, 80:240]
    assert float(centre.mean()) == pytest.approx(0.4 * box, rel=0.02)


def test_uniform_image_gives_no_response() -> None:
    rgb = np.full((480, 640, 3), 140, dtype=np.uint8)
    s = HowFeature()(_prepared(rgb)).values
    assert np.max(np.abs(s)) < 1e-3  # DC removed: only float32 rounding is left


def test_small_shift_changes_little_and_a_new_wrinkle_changes_much() -> None:
    how = HowFeature()

    def feature(scene: SyntheticScene) -> np.ndarray:
        return how(_prepared(render(scene)[0])).values

    base = feature(SyntheticScene(wrinkles=default_wrinkles(), noise=2.0, seed=0))

    def rel(v: np.ndarray) -> float:
        return float(np.linalg.norm(v - base) / np.linalg.norm(base))

    # Shifts of 3–4 px, far smaller than the smallest cell (80 px), with fresh noise.
    shifted = [
        rel(feature(SyntheticScene(wrinkles=default_wrinkles(), noise=2.0, shift_px=sh, seed=1)))
        for sh in ((3, 0), (0, 4), (-3, -2))
    ]
    extra = default_wrinkles() + (Wrinkle(300, 320, math.radians(-10), 5.0, 0.45),)
    wrinkled = rel(feature(SyntheticScene(wrinkles=extra, noise=2.0, seed=1)))
    assert max(shifted) < 0.06
    assert wrinkled > 0.15
    assert wrinkled > 4.0 * max(shifted)


def test_pyramid_and_single_level_filtering_agree() -> None:
    img = _prepared(render(SyntheticScene(wrinkles=default_wrinkles(), seed=2))[0])
    a = HowFeature(pyramid=True)(img).values
    b = HowFeature(pyramid=False)(img).values
    assert np.corrcoef(a, b)[0, 1] > 0.99
    assert np.linalg.norm(a - b) / np.linalg.norm(b) < 0.1


def test_pyramid_levels_keep_four_samples_per_wavelength() -> None:
    how = HowFeature()
    assert how.level_scales == (2,) * 4 + (4,) * 4 + (8,) * 4
    # Cells that a coarser level cannot divide keep the filter on a finer level.
    assert set(HowFeature(grid_cells_px=(90,), scale=2).level_scales) == {2}


def test_bad_parameters_are_rejected_with_the_argument_named() -> None:
    with pytest.raises(ValueError, match="grid_cells_px"):
        HowFeature(grid_cells_px=(81,))
    with pytest.raises(ValueError, match="wavelengths_px"):
        HowFeature(wavelengths_px=(3.0,))
    with pytest.raises(ValueError, match="scale"):
        HowFeature(scale=7)


def test_mismatched_working_image_is_invalid_not_a_crash() -> None:
    img = _prepared(np.zeros((240, 320, 3), np.uint8) + 100, scale=1)
    r = HowFeature()(img)
    assert not r.valid and "does not match" in r.reason
