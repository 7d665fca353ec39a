"""The shared image stage and the paper's comparison image features (HOG, colour histogram).

:class:`ImagePreparer` turns a camera frame into a :class:`~rtdom.perception.base.PreparedImage`
once per frame: area-downsampling by the integer working ``scale`` (default 2: 640×480 →
320×240), grey conversion (ITU-R BT.601 weights, as ``cv2.COLOR_RGB2GRAY``), foreground
segmentation (:mod:`rtdom.perception.segmentation`) and masking (background grey = 0).
HOW, HOG and the colour histogram all read the result, so a feature set with several of
them segments once. A frame that cannot be used (wrong shape or dtype, empty, segmenter
not ready, too little foreground) gives an invalid result with the reason.

* :class:`HogFeature`: OpenCV's HOG (``cv2.HOGDescriptor``; opencv-python-headless 4.x is
  pinned because 5.x removed it) over the whole masked working image as one window:
  cells of ``cell_px`` camera pixels, blocks of ``block_cells``² cells moved by one cell,
  ``bins`` unsigned orientation bins, L2-Hys block normalisation. Default 80-px cells on
  640×480: 7 × 5 blocks × 4 cells × 9 bins = 1260 values.
* :class:`ColorHistFeature`: the joint RGB histogram of the object's pixels with ``bins``
  per channel (default 8: 512 values), index r·bins² + g·bins + b, normalised to sum 1
  (the fraction of the object's pixels in each colour bin).

Runs in the perception process once per frame, single-threaded.
"""

from __future__ import annotations

import cv2
import numpy as np

from rtdom.perception.base import FeatureResult, PreparedImage, check_rgb
from rtdom.perception.segmentation import AllForeground, BackgroundGmmSegmenter, Segmenter

__all__ = ["ColorHistFeature", "HogFeature", "ImagePreparer"]


class ImagePreparer:
    """Camera frame → :class:`PreparedImage` for frames of one size.

    ``width_px`` × ``height_px``: the camera image [px]; ``scale``: working downsampling
    factor (divides both); ``segmenter``: None = no segmentation;
    ``min_foreground_fraction``: below this fraction of object pixels the frame is "all
    background" and invalid.
    """

    def __init__(
        self,
        width_px: int = 640,
        height_px: int = 480,
        scale: int = 2,
        segmenter: Segmenter | None = None,
        min_foreground_fraction: float = 0.005,
    ) -> None:
        if scale < 1 or width_px % scale or height_px % scale:
            raise ValueError(f"scale: {scale} must divide the image size {width_px}x{height_px}")
        if not 0.0 <= min_foreground_fraction < 1.0:
            raise ValueError(
                f"min_foreground_fraction: must be in [0, 1) (got {min_foreground_fraction})"
            )
        self.width_px, self.height_px, self.scale = width_px, height_px, scale
        self.segmenter: Segmenter = segmenter if segmenter is not None else AllForeground()
        w, h = width_px // scale, height_px // scale
        self.work_size = (w, h)
        self.min_foreground_px = max(1, int(np.ceil(min_foreground_fraction * w * h)))

    def working_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """The camera frame area-downsampled to the working resolution, (h, w, 3) uint8."""
        if self.scale == 1:
            return np.ascontiguousarray(rgb)
        return cv2.resize(rgb, self.work_size, interpolation=cv2.INTER_AREA)

    def learn_background(self, rgb: np.ndarray) -> None:
        """Give one empty-scene camera frame to a :class:`BackgroundGmmSegmenter`."""
        if not isinstance(self.segmenter, BackgroundGmmSegmenter):
            raise TypeError("learn_background: the segmenter is not a background model")
        why = check_rgb(rgb, self.width_px, self.height_px)
        if why:
            raise ValueError(f"rgb: {why}")
        self.segmenter.learn(self.working_rgb(rgb))

    def prepare(
        self, rgb: object, depth: np.ndarray | None = None
    ) -> tuple[PreparedImage | None, str]:
        """(prepared frame, "") or (None, reason). Never raises on frame contents."""
        why = check_rgb(rgb, self.width_px, self.height_px)
        if why:
            return None, why
        assert isinstance(rgb, np.ndarray)  # narrowed by check_rgb (for mypy)
        why = self.segmenter.not_ready()
        if why:
            return None, why
        small = self.working_rgb(rgb)
        grey_u8 = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        mask = self.segmenter.mask(small)
        n_fg = int(cv2.countNonZero(mask))
        if n_fg < self.min_foreground_px:
            return None, (
                f"all background: {n_fg} object pixels of {mask.size} "
                f"(< {self.min_foreground_px}); check the segmentation model and the camera view"
            )
        if n_fg < mask.size:
            grey_u8 = cv2.bitwise_and(grey_u8, mask)
        grey = grey_u8.astype(np.float32)
        grey *= np.float32(1.0 / 255.0)
        return (
            PreparedImage(
                grey=grey,
                grey_u8=grey_u8,
                rgb=small,
                mask=mask,
                scale=self.scale,
                foreground_px=n_fg,
                depth=depth,
            ),
            "",
        )


class HogFeature:
    """HOG of the masked working image as one window (see module doc); ``dim`` values."""

    name = "hog"

    def __init__(
        self,
        width_px: int = 640,
        height_px: int = 480,
        scale: int = 2,
        cell_px: int = 80,
        block_cells: int = 2,
        bins: int = 9,
    ) -> None:
        if cell_px % scale:
            raise ValueError(f"cell_px: {cell_px} must be a multiple of scale {scale}")
        c = cell_px // scale
        w, h = width_px // scale, height_px // scale
        if w % c or h % c:
            raise ValueError(
                f"cell_px: {cell_px} must divide the image size {width_px}x{height_px}"
            )
        if block_cells < 1 or block_cells > min(w // c, h // c):
            raise ValueError(
                f"block_cells: must be in [1, {min(w // c, h // c)}] (got {block_cells})"
            )
        if bins < 2:
            raise ValueError(f"bins: must be >= 2 (got {bins})")
        b = block_cells * c
        self.work_size = (w, h)
        self.scale = scale
        self._hog = cv2.HOGDescriptor((w, h), (b, b), (c, c), (c, c), bins)
        self.dim = int(self._hog.getDescriptorSize())

    def __call__(self, image: PreparedImage) -> FeatureResult:
        w, h = self.work_size
        if image.grey_u8.shape != (h, w):
            return FeatureResult.invalid(
                f"hog: working image {image.grey_u8.shape} is not ({h}, {w})"
            )
        return FeatureResult.ok(np.asarray(self._hog.compute(image.grey_u8)))


class ColorHistFeature:
    """Joint RGB histogram of the object's pixels, ``bins``³ values summing to 1."""

    name = "color_hist"

    def __init__(self, bins: int = 8) -> None:
        if not 2 <= bins <= 64:
            raise ValueError(f"bins: must be in [2, 64] (got {bins})")
        self.bins = bins
        self.dim = bins**3

    def __call__(self, image: PreparedImage) -> FeatureResult:
        b = self.bins
        mask = None if image.foreground_px == image.mask.size else image.mask
        hist = cv2.calcHist([image.rgb], [0, 1, 2], mask, [b, b, b], [0, 256, 0, 256, 0, 256])
        total = float(hist.sum())
        if total <= 0.0:
            return FeatureResult.invalid("color_hist: no object pixels")
        return FeatureResult.ok(hist.reshape(-1) / total)
