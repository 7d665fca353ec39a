"""Foreground segmentation with Gaussian mixtures (paper: HOW stage 1, "Foreground segmentation").

Two Gaussian-mixture segmenters and a pass-through, all producing a uint8 mask at the
working resolution (255 = object, 0 = background):

* :class:`ColourGmmSegmenter`: a colour model. A mixture for the object's colours and one
  for the background's are fitted once (scikit-learn ``GaussianMixture``) from a labelled
  frame or from pixel samples; the per-pixel decision (object if its weighted likelihood
  under the object mixture is higher) is then baked into a lookup table over quantised RGB
  (``levels``³ entries), so a frame costs one table lookup per pixel.
* :class:`BackgroundGmmSegmenter`: a background subtractor, OpenCV's MOG2 (the adaptive
  per-pixel Gaussian mixture of Zivkovic, in the family of Lee 2005 cited by the paper).
  It learns the empty scene from frames given to :meth:`~BackgroundGmmSegmenter.learn`;
  afterwards :meth:`~BackgroundGmmSegmenter.mask` uses ``learning_rate`` (default 0: the
  model is frozen, so an object that stays still is not absorbed into the background).
* :class:`AllForeground`: every pixel is the object (no segmentation).

A segmenter that has not been fitted reports it through ``not_ready`` (a reason), and the
frame is then invalid with that reason. ``mask`` runs in the perception process per frame;
fitting and learning happen once, at start-up or calibration.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import cv2
import numpy as np

__all__ = ["AllForeground", "BackgroundGmmSegmenter", "ColourGmmSegmenter", "Segmenter"]


@runtime_checkable
class Segmenter(Protocol):
    """Working-resolution RGB (h, w, 3) uint8 → mask (h, w) uint8 (255 = object)."""

    def not_ready(self) -> str:
        """Why the segmenter cannot run yet ("" when it can)."""
        ...

    def mask(self, rgb: np.ndarray) -> np.ndarray: ...


class AllForeground:
    """No segmentation: the whole frame is the object."""

    def __init__(self) -> None:
        self._mask: np.ndarray | None = None

    def not_ready(self) -> str:
        return ""

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        if self._mask is None or self._mask.shape != rgb.shape[:2]:
            self._mask = np.full(rgb.shape[:2], 255, dtype=np.uint8)
        return self._mask


class ColourGmmSegmenter:
    """Object/background colour mixtures, evaluated through a quantised-RGB lookup table.

    ``components``: Gaussians per mixture; ``levels``: quantisation levels per channel
    (a power of two, 8 … 256); ``seed`` makes the fit deterministic.
    """

    def __init__(self, components: int = 3, levels: int = 32, seed: int = 0) -> None:
        if components < 1:
            raise ValueError(f"components: must be >= 1 (got {components})")
        if levels not in (8, 16, 32, 64, 128, 256):
            raise ValueError(f"levels: must be a power of two from 8 to 256 (got {levels})")
        self.components, self.levels, self.seed = components, levels, seed
        self._shift = 8 - int(np.log2(levels))
        self._lut: np.ndarray | None = None
        self._idx: np.ndarray | None = None

    def not_ready(self) -> str:
        if self._lut is None:
            return "segmentation: the colour model is not fitted (fit it on a labelled frame first)"
        return ""

    def fit(self, rgb: np.ndarray, mask: np.ndarray, max_samples: int = 20000) -> None:
        """Fit from a frame ``rgb`` (h, w, 3) uint8 and its object ``mask`` (h, w), non-zero = object.

        Any resolution; the colour model does not depend on it.
        """
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb: must be (h, w, 3) uint8, got {rgb.dtype} {rgb.shape}")
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"mask: must have shape {rgb.shape[:2]}, got {mask.shape}")
        sel = mask.reshape(-1) != 0
        px = rgb.reshape(-1, 3)
        self.fit_pixels(px[sel], px[~sel], max_samples=max_samples)

    def fit_pixels(
        self, object_rgb: np.ndarray, background_rgb: np.ndarray, max_samples: int = 20000
    ) -> None:
        """Fit from sample colours: ``object_rgb`` (n, 3) and ``background_rgb`` (m, 3), 0 … 255."""
        # Imported here: scikit-learn costs ~0.5 s to import and only fitting needs it.
        from sklearn.mixture import GaussianMixture

        rng = np.random.default_rng(self.seed)
        models = []
        counts = []
        for name, px in (("object_rgb", object_rgb), ("background_rgb", background_rgb)):
            a = np.asarray(px, dtype=np.float64).reshape(-1, 3)
            if a.shape[0] < self.components:
                raise ValueError(
                    f"{name}: needs at least {self.components} pixels, got {a.shape[0]}"
                )
            counts.append(a.shape[0])
            if a.shape[0] > max_samples:
                a = a[rng.choice(a.shape[0], max_samples, replace=False)]
            gm = GaussianMixture(
                self.components, covariance_type="full", reg_covar=1.0, random_state=self.seed
            )
            models.append(gm.fit(a))
        # Bin centres of the quantised colour cube, scored once.
        step = 256 // self.levels
        c = np.arange(self.levels) * step + (step - 1) / 2.0
        r, g, b = np.meshgrid(c, c, c, indexing="ij")
        cube = np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1)
        prior = np.log(np.asarray(counts, dtype=np.float64) / sum(counts))
        fg = models[0].score_samples(cube) + prior[0]
        bg = models[1].score_samples(cube) + prior[1]
        self._lut = np.where(fg > bg, 255, 0).astype(np.uint8)

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        if self._lut is None:
            raise RuntimeError(self.not_ready())
        h, w = rgb.shape[:2]
        if self._idx is None or self._idx.shape != (h, w):
            self._idx = np.empty((h, w), dtype=np.int32)
        q = np.right_shift(rgb, self._shift).astype(np.int32)
        lv = self.levels
        np.multiply(q[:, :, 0], lv * lv, out=self._idx)
        self._idx += q[:, :, 1] * lv
        self._idx += q[:, :, 2]
        return self._lut[self._idx]


class BackgroundGmmSegmenter:
    """OpenCV MOG2 background subtraction at the working resolution.

    ``history`` frames [count] and ``var_threshold`` (squared Mahalanobis distance) as in
    ``cv2.createBackgroundSubtractorMOG2``; ``learning_rate`` used by :meth:`mask`
    (0 = frozen, −1 = OpenCV's automatic rate); ``min_background_frames`` frames must be
    learned before masks are produced.
    """

    def __init__(
        self,
        history: int = 200,
        var_threshold: float = 16.0,
        learning_rate: float = 0.0,
        min_background_frames: int = 10,
    ) -> None:
        if history < 1 or not var_threshold > 0.0:
            raise ValueError("history, var_threshold: must be positive")
        if not (learning_rate == -1.0 or 0.0 <= learning_rate <= 1.0):
            raise ValueError(f"learning_rate: must be -1 or in [0, 1] (got {learning_rate})")
        self.learning_rate = float(learning_rate)
        self.min_background_frames = int(min_background_frames)
        self._mog = cv2.createBackgroundSubtractorMOG2(
            history=history, varThreshold=var_threshold, detectShadows=False
        )
        self.frames_learned = 0

    def not_ready(self) -> str:
        if self.frames_learned < self.min_background_frames:
            return (
                f"segmentation: the background model has learned {self.frames_learned} of "
                f"{self.min_background_frames} empty-scene frames"
            )
        return ""

    def learn(self, rgb: np.ndarray) -> None:
        """Add one frame of the empty scene (working resolution, (h, w, 3) uint8)."""
        self._mog.apply(rgb, learningRate=-1.0)
        self.frames_learned += 1

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        m = self._mog.apply(rgb, learningRate=self.learning_rate)
        return m  # type: ignore[no-any-return]
