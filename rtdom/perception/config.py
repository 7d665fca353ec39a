"""Config section of perception: which features, and the parameters of every extractor.

``PerceptionConfig.features`` is a list of feature specs composed into one vector
(:mod:`rtdom.perception.spec`), e.g. ``["centroid", "distance(0,1)"]`` (the paper's 4-D
rolled-towel feature), ``["centroid", "surface_variation"]`` (the plastic sheet),
``["positions"]`` (peg-in-hole), ``["fpfh(bins=135)"]`` (towel folding),
``["how", "hog"]`` (HOW + HOG). Point features read the markers' 3-D positions; their
number is the number of marker colours. In lockstep, ``[perception.points] cloud =
"object_vertices"`` gives them every vertex of the simulated object instead (towel folding's
FPFH of the whole surface).

The perception process (:mod:`rtdom.runtime.perception_process`) publishes that vector as
the feature ``name`` and reads its frames from ``source`` (:class:`SourceConfig`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from rtdom.schema import param
from rtdom.world.markers import MARKER_COLOURS_RGB

__all__ = [
    "ColorHistConfig",
    "CalibrationConfig",
    "CharucoBoardConfig",
    "HogConfig",
    "HowConfig",
    "MarkerConfig",
    "PerceptionConfig",
    "PointFeaturesConfig",
    "SegmentationConfig",
    "SourceConfig",
]

#: A feature name is one Zenoh key chunk (rtdom.transport.keys.check_chunk, copied here
#: because perception does not import transport).
_NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


@dataclass(frozen=True)
class HowConfig:
    """HOW: the Gabor bank g(x, y; λ, θ, φ, σ, γ) and the grid cell sizes (camera pixels)."""

    wavelengths_px: tuple[float, ...] = param(
        (8.0, 16.0, 32.0), "Gabor wavelengths lambda [camera px]", gt=0.0
    )
    orientations: int = param(4, "orientations theta = k*pi/n, k = 0..n-1", ge=1, le=32)
    sigma_per_wavelength: float = param(
        0.56, "Gaussian sigma as a multiple of lambda (0.56: about one octave)", gt=0.0, le=4.0
    )
    gamma: float = param(0.5, "spatial aspect ratio gamma of the envelope", gt=0.0, le=4.0)
    phase_rad: float = param(
        math.pi / 2.0, "phase offset phi [rad] (pi/2: even kernel; unused by 'energy')"
    )
    response: Literal["energy", "abs"] = param(
        "energy", "filtered value: quadrature energy, or |real response| of the phi kernel"
    )
    grid_cells_px: tuple[int, ...] = param(
        (80, 160, 320), "grid cell sizes g_j [camera px]; 8x6 + 4x3 + 2x2 cells on 640x480", ge=1
    )
    pyramid: bool = param(True, "filter long wavelengths on a coarser pyramid level (faster)")

    def validate(self) -> None:
        if not self.wavelengths_px:
            raise ValueError("wavelengths_px: needs at least one wavelength")
        if not self.grid_cells_px:
            raise ValueError("grid_cells_px: needs at least one cell size")


@dataclass(frozen=True)
class HogConfig:
    """HOG comparison feature (cv2.HOGDescriptor over the whole working image)."""

    cell_px: int = param(80, "HOG cell size [camera px]; must divide the image size", ge=2)
    block_cells: int = param(2, "block size [cells]; blocks move by one cell", ge=1, le=8)
    bins: int = param(9, "unsigned orientation bins", ge=2, le=36)


@dataclass(frozen=True)
class ColorHistConfig:
    """Colour histogram comparison feature (joint RGB of the object's pixels)."""

    bins: int = param(8, "bins per channel (bins^3 values)", ge=2, le=64)


@dataclass(frozen=True)
class SegmentationConfig:
    """Foreground segmentation before the image features (Gaussian mixtures)."""

    method: Literal["none", "colour_gmm", "background_gmm"] = param(
        "none",
        "none; colour_gmm (object/background colour mixtures, fitted once); "
        "background_gmm (MOG2 background model learned from empty-scene frames)",
    )
    min_foreground_fraction: float = param(
        0.005, "fewer object pixels than this fraction: frame is 'all background'", ge=0.0, lt=1.0
    )
    gmm_components: int = param(3, "colour_gmm: Gaussians per mixture", ge=1, le=16)
    colour_levels: int = param(
        32, "colour_gmm: lookup-table levels per channel (power of 2)", ge=8, le=256
    )
    mog2_history: int = param(200, "background_gmm: MOG2 history [frames]", ge=1)
    mog2_var_threshold: float = param(16.0, "background_gmm: MOG2 variance threshold", gt=0.0)
    mog2_learning_rate: float = param(
        0.0, "background_gmm: learning rate while running (0 = frozen, -1 = auto)", ge=-1.0, le=1.0
    )
    mog2_min_background_frames: int = param(
        10, "background_gmm: empty-scene frames needed before masks are produced", ge=1
    )

    def validate(self) -> None:
        if self.colour_levels & (self.colour_levels - 1):
            raise ValueError(f"colour_levels: must be a power of two (got {self.colour_levels})")
        if self.mog2_learning_rate < 0.0 and self.mog2_learning_rate != -1.0:
            raise ValueError("mog2_learning_rate: must be -1 or in [0, 1]")


@dataclass(frozen=True)
class PointFeaturesConfig:
    """Defaults of the point features (surface variation, normals, FPFH)."""

    neighbours_k: int = param(8, "surface variation: neighbourhood size k (point included)", ge=3)
    normal_k: int = param(10, "normals by local PCA: neighbourhood size k", ge=3)
    normal_viewpoint_m: tuple[float, float, float] = param(
        (0.95, 0.0, 0.85),
        "normals turn toward this point: the camera position in the base frame [m]",
        length=3,
    )
    require_all: bool = param(
        False,
        "a hidden marked point makes the point features invalid (the loop holds) instead of "
        "computing them from the visible points",
    )
    cloud: Literal["markers", "object_vertices"] = param(
        "markers",
        "the point features' input: the marked feedback points, or every vertex of the "
        "simulated object (the surface a depth camera sees, for cloud features such as fpfh; "
        "lockstep only: the daemon's perception refuses it)",
    )


@dataclass(frozen=True)
class MarkerConfig:
    """Coloured markers on the feedback points (one colour per point, in order).

    The defaults are the simulated world's markers (:mod:`rtdom.world.markers`): its colours,
    and ``radius_m = "auto"`` for its sphere radius.
    """

    colours_rgb: tuple[tuple[int, int, int], ...] = param(
        MARKER_COLOURS_RGB,
        "marker colours (r, g, b) 0..255, one per feedback point",
        ge=0,
        le=255,
    )
    tolerance: int = param(40, "per-channel colour tolerance [0..255]", ge=0, le=255)
    min_pixels: int = param(20, "fewest marker pixels at full resolution, else occluded", ge=1)
    search_scale: int = param(4, "subsampling of the coarse colour search", ge=1, le=16)
    depth_min_m: float = param(0.05, "nearest valid depth [m]", gt=0.0)
    depth_max_m: float = param(5.0, "farthest valid depth [m]", gt=0.0)
    min_depth_fraction: float = param(
        0.3, "fraction of a marker's pixels that need a valid depth", gt=0.0, le=1.0
    )
    radius_m: float | Literal["auto"] = param(
        "auto",
        "radius of spherical markers centred on the feedback points [m]: the perception "
        "process fits a sphere of this radius to each marker's surface pixels to find its "
        "centre; 0 for flat markers (stickers); 'auto': the simulated world's marker radius "
        "for [world].object (0.008 m; 0.023 m on the towel)",
        ge=0.0,
        le=0.1,
    )

    def validate(self) -> None:
        if not self.colours_rgb:
            raise ValueError("colours_rgb: needs at least one marker colour")
        if len(set(self.colours_rgb)) != len(self.colours_rgb):
            raise ValueError("colours_rgb: two markers share a colour (they would be ambiguous)")
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError("depth_min_m: must be < depth_max_m")


@dataclass(frozen=True)
class SourceConfig:
    """Where the perception process reads camera frames.

    ``zenoh`` (alias ``sim``): RGB-D frames (``RgbdFrameMsg``) on ``rtdom/{robot}/camera/rgbd``,
    from the simulated world's process or a camera driver, with intrinsics and the camera
    pose in every frame. ``opencv``: a ``cv2.VideoCapture`` device; ``video``: a recorded
    file. Both of these are RGB only: point features (markers to 3-D) are invalid, image
    features work. ``markers``: no camera at all: the simulated world's ground-truth marker
    positions (the feature ``gt_markers``, robot base frame, published by ``rtdom sim`` at the
    camera rate from its physics thread) stand in for the located markers; point features
    work, image features are invalid. It measures the loop without the simulated camera's
    render and marker detection (``tools/bench_loop.py --camera markers``), on a machine
    too slow to render at 30 Hz; it is not a sensor a robot has.
    """

    kind: Literal["zenoh", "sim", "opencv", "video", "markers"] = param(
        "zenoh",
        "zenoh / sim (RGB-D frames over Zenoh), opencv (a capture device, RGB only), "
        "video (a recorded file, RGB only) or markers (the simulated world's ground-truth "
        "marker positions, no camera: point features only)",
    )
    device: int = param(0, "opencv: cv2.VideoCapture device index", ge=0, le=255)
    path: str = param("", "video: path of the recorded file (.mp4, .avi, …)")
    loop: bool = param(False, "video: start again at the end (false: the process exits 0)")
    rate_hz: float = param(
        0.0, "video: playback rate [Hz]; 0 = the file's frame rate (30 if it has none)", ge=0.0
    )
    stall_warn_s: float = param(
        2.0, "warn (at most once per this interval) when no frame arrives for this long [s]", gt=0.0
    )

    def validate(self) -> None:
        if self.kind == "video" and not self.path:
            raise ValueError("path: the video source needs the path of a recorded file")


@dataclass(frozen=True)
class PerceptionConfig:
    """Perception: the composed feature vector and the extractors' parameters."""

    features: tuple[str, ...] = param(
        ("how",), "feature specs composed in order, e.g. ['centroid', 'distance(0,1)']"
    )
    name: str = param(
        "shape",
        "feature name: the process publishes the composed vector on rtdom/{robot}/features/{name}",
    )
    cv_threads: int = param(
        1,
        "OpenCV worker threads in the perception process (1: leave the other cores free)",
        ge=1,
        le=64,
    )
    source: SourceConfig = param(SourceConfig(), "camera frames of the perception process")
    width_px: int = param(640, "camera image width [px]", ge=16, le=4096)
    height_px: int = param(480, "camera image height [px]", ge=16, le=4096)
    working_scale: int = param(
        2,
        "image features run on the frame downsampled by this factor (640x480 -> 320x240)",
        ge=1,
        le=16,
    )
    how: HowConfig = param(HowConfig(), "HOW feature")
    hog: HogConfig = param(HogConfig(), "HOG feature")
    color_hist: ColorHistConfig = param(ColorHistConfig(), "colour histogram feature")
    segmentation: SegmentationConfig = param(SegmentationConfig(), "foreground segmentation")
    points: PointFeaturesConfig = param(PointFeaturesConfig(), "point features")
    markers: MarkerConfig = param(MarkerConfig(), "marker tracking")

    def validate(self) -> None:
        if not self.features:
            raise ValueError("features: needs at least one feature spec")
        if not _NAME_RE.fullmatch(self.name):
            raise ValueError(
                f"name: must be 1-64 letters, digits, '-' or '_' (got {self.name!r}); it is "
                "one chunk of a Zenoh key"
            )
        if self.width_px % self.working_scale or self.height_px % self.working_scale:
            raise ValueError(
                f"working_scale: {self.working_scale} must divide {self.width_px}x{self.height_px}"
            )
        # Building the extractors checks every spec and cross-field constraint (cell sizes
        # dividing the image, wavelengths above Nyquist …) with the same code that runs.
        from rtdom.perception.spec import build_feature_set

        try:
            build_feature_set(self)
        except ValueError as exc:
            raise ValueError(f"features: {exc}") from None


#: The ArUco dictionaries a calibration board may use (OpenCV's predefined names).
ArucoDictionary = Literal[
    "DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_5X5_100", "DICT_6X6_250", "DICT_7X7_250"
]


@dataclass(frozen=True)
class CharucoBoardConfig:
    """The ChArUco board of ``rtdom calibrate camera`` (OpenCV's ``cv2.aruco.CharucoBoard``).

    Print it (or let the simulated scene render it) with the squares and markers at exactly
    these sizes: the calibration's scale comes from ``square_m``. The default, 7 × 5 squares
    of 30 mm with 22 mm markers, is 0.21 × 0.15 m inside a ``margin_m`` white border; at the
    simulated camera's 0.8 m a square spans about 22 px.
    """

    squares_x: int = param(7, "squares along the board's x (its long side)", ge=3, le=20)
    squares_y: int = param(5, "squares along the board's y", ge=3, le=20)
    square_m: float = param(0.030, "side of one chessboard square [m]", gt=0.001, le=0.2)
    marker_m: float = param(0.022, "side of one ArUco marker inside a white square [m]", gt=0.0)
    dictionary: ArucoDictionary = param("DICT_5X5_100", "OpenCV predefined ArUco dictionary")
    margin_m: float = param(0.010, "white border around the squares [m]", ge=0.0, le=0.1)

    def validate(self) -> None:
        if not self.marker_m < self.square_m:
            raise ValueError(
                f"marker_m: {self.marker_m:g} m must be smaller than square_m ({self.square_m:g} m)"
            )

    @property
    def size_m(self) -> tuple[float, float]:
        """Outer (width, height) of the board including the margin [m]."""
        return (
            self.squares_x * self.square_m + 2.0 * self.margin_m,
            self.squares_y * self.square_m + 2.0 * self.margin_m,
        )


@dataclass(frozen=True)
class CalibrationConfig:
    """``rtdom calibrate camera``: eye-to-hand calibration with a ChArUco board in a gripper.

    Mount (the convention the pose sampler assumes; the exact board-in-gripper pose is solved,
    not configured): the fingers pinch the board's long edge at its middle, so the board lies
    in the TCP's x–z plane, hangs ``hang_m`` (gap plus border) beyond the TCP along the tool's
    z axis, and its printed face looks along the tool's +y axis.
    """

    arm: Literal["left", "right"] = param("left", "the arm that holds the board")
    poses: int = param(20, "poses the arm visits (each one image)", ge=1, le=200)
    min_views: int = param(
        8, "fewest poses in which the board must be found, else the calibration refuses", ge=3
    )
    min_corners: int = param(
        10, "a pose counts as a view when at least this many ChArUco corners are found", ge=4
    )
    camera_guess_base_m: tuple[float, float, float] = param(
        (0.98, 0.0, 0.80),
        "roughly where the camera is, robot base frame [m] (10 cm is close enough): the board "
        "is turned toward it. Default: the simulated camera",
        length=3,
    )
    half_range_m: tuple[float, float, float] = param(
        (0.08, 0.06, 0.05),
        "TCP positions are drawn within this of (0.40, ±0.15, 0.30), base frame [m], and "
        "inside the arm's [envelope] box",
        length=3,
        ge=0.0,
        le=0.3,
    )
    tilt_deg: float = param(
        25.0, "largest random turn of the board away from facing the camera [deg]", ge=0.0, le=60.0
    )
    hang_m: float = param(
        0.015, "gap between the TCP and the board's top edge along the tool z axis [m]", ge=0.0
    )
    table_clearance_m: float = param(
        0.04, "the board's lowest corner stays this far above the table top [m]", ge=0.0
    )
    settle_s: float = param(
        0.3, "wait this long at each pose, arm at rest, before the image [s]", ge=0.0, le=10.0
    )
    seed: int = param(0, "seed of the pose sampler", ge=0)
    method: Literal["park", "tsai", "horaud", "andreff", "daniilidis"] = param(
        "park", "cv2.calibrateHandEye method (eye-to-hand form)"
    )
    fragment: str = param(
        "camera_calibration.toml",
        "where the result is written, relative to the config file's folder (or the current "
        "folder without a config file); include it with include = [...]",
    )
    board: CharucoBoardConfig = param(CharucoBoardConfig(), "the ChArUco board")
