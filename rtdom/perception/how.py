"""HOW: Histogram of Oriented Wrinkles (paper, Algorithm "Computing HOW features").

Pipeline (paper, Fig. "Pipeline for HOW-feature computation"): foreground segmentation
with a Gaussian mixture (done once per frame by :class:`~rtdom.perception.image.ImagePreparer`,
shared with HOG and the colour histogram), a Gabor filter bank over wavelengths λ and
orientations θ, and grid histograms at several cell sizes that accumulate the filtered
values per cell, stacked into one vector.

The Gabor kernel is the paper's

    g(x, y; λ, θ, φ, σ, γ) = exp(−(x′² + γ² y′²) / (2σ²)) · sin(2π x′/λ + φ),
    x′ = x cos θ + y sin θ,   y′ = −x sin θ + y cos θ,

with x to the right and y down in the image [px], θ the direction of the normal to the
stripes [rad] and σ = ``sigma_per_wavelength`` · λ. Two responses are offered:

* ``"energy"`` (default): the quadrature energy √((I∗g_φ)² + (I∗g_{φ+π/2})²), the local
  amplitude of the wrinkle pattern at (λ, θ). It does not depend on φ or on where a
  wrinkle falls within one wavelength, which makes HOW change little under shifts smaller
  than a grid cell (the paper's stated invariance).
* ``"abs"``: |I ∗ g_φ|, the paper's single real kernel taken as a magnitude.

Even kernels (the cos part) have their DC removed (a Morlet-style correction) so that
uniform brightness gives no response. Kernels are scaled by 2 / Σ envelope, so a grating
of amplitude a (grey levels in [0, 1]) at the matched λ and θ gives an energy of about a
(less the area downsampling's attenuation, under 10 % at 4 samples per wavelength).

Grid histograms: for each filter d_i and each cell size g_j [px], pixel (w, h) adds
d_i(I)(w, h) to cell (trunc(w / g_j), trunc(h / g_j)); the last row or column of cells
is partial when g_j does not divide the image. The vector is ordered filter-major, then
cell size, then cell row, then cell column: s[i, j, y, x] flattened (:meth:`HowFeature.layout`).

Working resolution: the frame is area-downsampled by the integer ``scale`` before
filtering (default 2: 640×480 → 320×240). λ, σ and the cell sizes are given in camera
pixels and divided by ``scale``; every cell is a whole number of working pixels, so the
invariant "a cell's value is the sum of the filtered image over that cell" holds exactly
on the working image (:meth:`HowFeature.filtered`). Filtering is a product with kernel
spectra precomputed at construction (real FFT, float32), with a reflected border so the
image edge does not look like a wrinkle.

Default: 3 wavelengths (8, 16, 32 px) × 4 orientations (0°, 45°, 90°, 135°) = 12 filters;
cells of 80, 160 and 320 px on 640×480 give 8×6 + 4×3 + 2×2 = 64 cells; 12 × 64 = 768,
the paper's HOW dimension.

Runs in the perception process once per frame (30 FPS), single-threaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from rtdom.perception.base import FeatureResult, PreparedImage

__all__ = ["GaborFilter", "HowFeature", "gabor_bank", "gabor_kernel", "grid_histogram"]

Response = Literal["energy", "abs"]


@dataclass(frozen=True)
class GaborFilter:
    """One filter of the bank, in camera pixels: wavelength λ [px], orientation θ [rad]."""

    wavelength_px: float
    theta_rad: float


def _half_size(sigma_px: float, gamma: float) -> int:
    """Kernel half-size: 3 standard deviations of the envelope along its long axis [px]."""
    return int(math.ceil(3.0 * sigma_px * max(1.0, 1.0 / gamma)))


def _envelope(
    half_px: int, theta_rad: float, sigma_px: float, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """(Gaussian envelope, x′) on the (2h+1)² kernel grid; element [h + y, h + x]."""
    r = np.arange(-half_px, half_px + 1, dtype=np.float64)
    x, y = np.meshgrid(r, r)
    xp = x * math.cos(theta_rad) + y * math.sin(theta_rad)
    yp = -x * math.sin(theta_rad) + y * math.cos(theta_rad)
    return np.exp(-(xp**2 + gamma**2 * yp**2) / (2.0 * sigma_px**2)), xp


def gabor_kernel(
    wavelength_px: float,
    theta_rad: float,
    phase_rad: float,
    sigma_px: float,
    gamma: float,
    half_px: int | None = None,
) -> np.ndarray:
    """The paper's g(x, y; λ, θ, φ, σ, γ) sampled on a (2h+1)² grid, float64, unscaled.

    ``half_px`` h defaults to 3 standard deviations of the envelope along its long axis.
    Element [h + y, h + x] holds g(x, y).
    """
    if half_px is None:
        half_px = _half_size(sigma_px, gamma)
    env, xp = _envelope(half_px, theta_rad, sigma_px, gamma)
    return env * np.sin(2.0 * math.pi * xp / wavelength_px + phase_rad)  # type: ignore[no-any-return]


def gabor_bank(wavelengths_px: tuple[float, ...], orientations: int) -> list[GaborFilter]:
    """Filters ordered wavelength-major: θ_k = k·π / orientations, k = 0 … orientations−1."""
    return [
        GaborFilter(float(lam), k * math.pi / orientations)
        for lam in wavelengths_px
        for k in range(orientations)
    ]


def grid_histogram(filtered: np.ndarray, cell_px: int) -> np.ndarray:
    """Sum of each (n, h, w) filtered image over cells of ``cell_px`` working pixels.

    Returns (n, ceil(h / cell), ceil(w / cell)) float64; cell (y, x) covers rows
    [y·cell, (y+1)·cell) and columns [x·cell, (x+1)·cell), truncated at the image edge.
    """
    _, h, w = filtered.shape
    cols = np.add.reduceat(filtered, np.arange(0, w, cell_px), axis=2, dtype=np.float64)
    return np.add.reduceat(cols, np.arange(0, h, cell_px), axis=1)  # type: ignore[no-any-return]


#: A filter runs at the coarsest pyramid level that still has this many samples per
#: wavelength (well above the Nyquist limit of 2), which keeps every kernel small.
PYRAMID_MIN_WAVELENGTH_PX = 4.0


@dataclass
class _Level:
    """One pyramid level: the filters that run on it and their precomputed spectra."""

    scale: int  # camera px per level px
    factor: int  # level px per working px, along each axis (1, 2, 4 …)
    size: tuple[int, int]  # (w, h) [level px]
    filters: np.ndarray  # indices into HowFeature.filters
    pad: int  # reflected border [level px], >= every kernel's half-size
    spectra: np.ndarray  # (k, fft_h, fft_w // 2 + 1) complex64: phase φ kernels, then φ + π/2
    padded: np.ndarray  # (fft_h, fft_w) float32 work buffer
    cells: tuple[int, ...]  # cell sizes [level px]


class HowFeature:
    """The HOW extractor for frames of one size; ``dim`` = filters × Σ cells.

    Parameters are in camera pixels; ``scale`` is the working downsampling factor and
    must divide the image size and every cell size. Each filter is evaluated on the
    coarsest level of a 2× pyramid of the working image that keeps at least
    ``PYRAMID_MIN_WAVELENGTH_PX`` samples per wavelength and still divides the image and
    every cell; its cell sums are weighted by the number of working pixels one level pixel
    stands for, so every value is a sum over working pixels (:meth:`filtered` gives the
    filtered images at the working resolution, on which the grid invariant holds exactly).
    """

    name = "how"

    def __init__(
        self,
        width_px: int = 640,
        height_px: int = 480,
        scale: int = 2,
        wavelengths_px: tuple[float, ...] = (8.0, 16.0, 32.0),
        orientations: int = 4,
        sigma_per_wavelength: float = 0.56,
        gamma: float = 0.5,
        phase_rad: float = math.pi / 2.0,
        response: Response = "energy",
        grid_cells_px: tuple[int, ...] = (80, 160, 320),
        pyramid: bool = True,
    ) -> None:
        if scale < 1 or width_px % scale or height_px % scale:
            raise ValueError(f"scale: {scale} must divide the image size {width_px}x{height_px}")
        if not wavelengths_px or any(lam / scale < 2.0 for lam in wavelengths_px):
            raise ValueError(
                f"wavelengths_px: each must be >= 2 working pixels, i.e. >= {2 * scale} camera px "
                f"at scale {scale} (got {wavelengths_px})"
            )
        if orientations < 1:
            raise ValueError(f"orientations: must be >= 1 (got {orientations})")
        if not sigma_per_wavelength > 0.0 or not gamma > 0.0:
            raise ValueError("sigma_per_wavelength, gamma: must be > 0")
        if response not in ("energy", "abs"):
            raise ValueError(f"response: must be 'energy' or 'abs' (got {response!r})")
        if not grid_cells_px or any(g < scale or g % scale for g in grid_cells_px):
            raise ValueError(
                f"grid_cells_px: each cell size must be a positive multiple of scale {scale} "
                f"(got {grid_cells_px})"
            )
        self.width_px, self.height_px, self.scale = width_px, height_px, scale
        self.response: Response = response
        self.filters = gabor_bank(tuple(wavelengths_px), orientations)
        self.grid_cells_px = tuple(grid_cells_px)
        self.cells_work = tuple(g // scale for g in grid_cells_px)
        w, h = width_px // scale, height_px // scale
        self.work_size = (w, h)
        self.grid_shapes = tuple((-(-h // c), -(-w // c)) for c in self.cells_work)
        self._cell_offsets = np.cumsum([0] + [r * c for r, c in self.grid_shapes])
        self._n_filters = len(self.filters)
        self.dim = self._n_filters * int(self._cell_offsets[-1])

        def level_ok(s: int) -> bool:
            return (
                width_px % s == 0 and height_px % s == 0 and all(g % s == 0 for g in grid_cells_px)
            )

        per_level: dict[int, list[int]] = {}
        for i, f in enumerate(self.filters):
            s = scale
            while (
                pyramid
                and f.wavelength_px / (2 * s) >= PYRAMID_MIN_WAVELENGTH_PX
                and level_ok(2 * s)
            ):
                s *= 2
            per_level.setdefault(s, []).append(i)
        phases = (phase_rad, phase_rad + math.pi / 2.0) if response == "energy" else (phase_rad,)
        self._levels: list[_Level] = []
        for s in sorted(per_level):
            idx = per_level[s]
            kernels: list[np.ndarray] = []
            for phase in phases:
                for i in idx:
                    lam = self.filters[i].wavelength_px / s
                    sigma = sigma_per_wavelength * lam
                    theta = self.filters[i].theta_rad
                    kh = _half_size(sigma, gamma)
                    env, _ = _envelope(kh, theta, sigma, gamma)
                    k = gabor_kernel(lam, theta, phase, sigma, gamma, kh)
                    k = k - env * (k.sum() / env.sum())  # remove DC: uniform grey gives 0
                    kernels.append(k * (2.0 / env.sum()))
            lw, lh = width_px // s, height_px // s
            pad = max(k.shape[0] // 2 for k in kernels)
            # Padded FFT size: output pixels never read across the wrap-around.
            fh = cv2.getOptimalDFTSize(lh + 2 * pad)
            fw = cv2.getOptimalDFTSize(lw + 2 * pad)
            spectra = np.empty((len(kernels), fh, fw // 2 + 1), dtype=np.complex64)
            buf = np.zeros((fh, fw), dtype=np.float64)
            for n, k in enumerate(kernels):
                buf[:] = 0.0
                kh = k.shape[0] // 2
                buf[: 2 * kh + 1, : 2 * kh + 1] = k
                # Kernel centre moved to index (0, 0), wrapped: the response lines up with the image.
                spectra[n] = np.fft.rfft2(np.roll(buf, (-kh, -kh), axis=(0, 1))).astype(
                    np.complex64
                )
            self._levels.append(
                _Level(
                    scale=s,
                    factor=s // scale,
                    size=(lw, lh),
                    filters=np.asarray(idx, dtype=np.intp),
                    pad=pad,
                    spectra=spectra,
                    padded=np.zeros((fh, fw), dtype=np.float32),
                    cells=tuple(g // s for g in grid_cells_px),
                )
            )
        self._out = np.zeros((self._n_filters, int(self._cell_offsets[-1])))

    @property
    def level_scales(self) -> tuple[int, ...]:
        """Camera px per level px of each filter (which pyramid level it runs on)."""
        out = [0] * self._n_filters
        for lv in self._levels:
            for i in lv.filters:
                out[int(i)] = lv.scale
        return tuple(out)

    def layout(self) -> list[tuple[int, int, int, int]]:
        """(filter i, cell size j, cell row y, cell column x) of every vector entry, in order."""
        out: list[tuple[int, int, int, int]] = []
        for i in range(self._n_filters):
            for j, (rows, cols) in enumerate(self.grid_shapes):
                out.extend((i, j, y, x) for y in range(rows) for x in range(cols))
        return out

    def _pyramid(self, grey: np.ndarray) -> dict[int, np.ndarray]:
        """The grey image at every level's scale (2× area averaging per step)."""
        images = {self.scale: grey}
        current, s = grey, self.scale
        for lv in self._levels:
            while s < lv.scale:
                s *= 2
                current = cv2.resize(
                    current, (self.width_px // s, self.height_px // s), interpolation=cv2.INTER_AREA
                )
                images[s] = current
        return images

    def _respond(self, lv: _Level, grey: np.ndarray) -> np.ndarray:
        """(filters on the level, h, w) float32 responses d_i of the level image ``grey``."""
        lw, lh = lv.size
        p = lv.pad
        fh, fw = lv.padded.shape
        cv2.copyMakeBorder(
            grey, p, fh - lh - p, p, fw - lw - p, cv2.BORDER_REFLECT_101, dst=lv.padded
        )
        spec = np.fft.rfft2(lv.padded)
        resp = np.fft.irfft2(spec[None, :, :] * lv.spectra, s=(fh, fw))[:, p : p + lh, p : p + lw]
        n = len(lv.filters)
        out = np.sqrt(resp[:n] ** 2 + resp[n:] ** 2) if self.response == "energy" else np.abs(resp)
        return out.astype(np.float32, copy=False)

    def filtered(self, grey: np.ndarray) -> np.ndarray:
        """The filtered images d_i(I), (filters, h, w) float32 >= 0, at the working resolution.

        ``grey`` (h, w) float32 in [0, 1] (background already 0). A filter evaluated on a
        coarser level is replicated to the working resolution (each level pixel stands for
        factor² working pixels), so sums over cells are the same as in the feature.
        Not on the hot path (tests, visualisation).
        """
        w, h = self.work_size
        out = np.empty((self._n_filters, h, w), dtype=np.float32)
        images = self._pyramid(grey)
        for lv in self._levels:
            r = self._respond(lv, images[lv.scale])
            if lv.factor > 1:
                r = np.repeat(np.repeat(r, lv.factor, axis=1), lv.factor, axis=2)
            out[lv.filters] = r
        return out

    def __call__(self, image: PreparedImage) -> FeatureResult:
        """HOW vector of a prepared frame (dim values, filter-major; see module doc)."""
        w, h = self.work_size
        if image.grey.shape != (h, w) or image.scale != self.scale:
            return FeatureResult.invalid(
                f"how: working image {image.grey.shape} at scale {image.scale} does not match "
                f"the configured ({h}, {w}) at scale {self.scale}"
            )
        images = self._pyramid(image.grey)
        off = self._cell_offsets
        for lv in self._levels:
            d = self._respond(lv, images[lv.scale])
            weight = float(lv.factor * lv.factor)
            for j, c in enumerate(lv.cells):
                sums = grid_histogram(d, c)
                self._out[lv.filters, off[j] : off[j + 1]] = (
                    sums.reshape(len(lv.filters), -1) * weight
                )
        return FeatureResult.ok(self._out.reshape(-1).copy())
