"""Feature specs: a small grammar, a registry of extractors, and the composed :class:`FeatureSet`.

A spec is ``name`` or ``name(arg, …, key=value, …)``; values are integers, numbers,
``true``/``false`` or bare words. The registry (``FEATURES``):

=======================  =====  =====================================================
spec                     kind   vector
=======================  =====  =====================================================
``centroid``             point  3 [m]
``positions``            point  3N [m]
``midpoints``            point  3N/2 [m], centres of points (1, 2), (3, 4), …
``distance(i, j)``       point  1 [m²], ‖p_i − p_j‖²
``distances``            point  N(N−1)/2 [m²]
``surface_variation``    point  1 (mean σ) or N (``per_point=true``); ``k=``, ``radius=``
``fpfh``                 point  ``bins=`` (default 135); ``k=``, ``radius=`` for normals
``how``                  image  768 by default; keyword overrides of the [how] section
``hog``                  image  1260 by default; keyword overrides of the [hog] section
``color_hist``           image  512 by default; ``bins=``
=======================  =====  =====================================================

Unknown names or keywords raise ``ValueError`` listing the valid ones. A
:class:`FeatureSet` concatenates its extractors in spec order; it is valid only when
every part is, and its reason names the failing part.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from rtdom.perception.base import FeatureResult, ImageFeature, PointFeature
from rtdom.perception.how import HowFeature
from rtdom.perception.image import ColorHistFeature, HogFeature, ImagePreparer
from rtdom.perception.points import (
    Centroid,
    Distance,
    Distances,
    ExtendedFpfh,
    Midpoints,
    Positions,
    SurfaceVariation,
)
from rtdom.perception.segmentation import BackgroundGmmSegmenter, ColourGmmSegmenter, Segmenter

if TYPE_CHECKING:
    # Only the type: the config validates itself by building a FeatureSet (config -> spec at
    # run time), so a run-time import back would make the two modules a cycle.
    from rtdom.perception.config import PerceptionConfig

__all__ = ["FEATURES", "FeatureSet", "Spec", "build_feature_set", "make_segmenter", "parse_spec"]

Value = int | float | bool | str

_SPEC = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\((.*)\))?\s*$", re.DOTALL)
_KEY = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*(.+?)\s*$")


@dataclass(frozen=True)
class Spec:
    """A parsed spec: ``name``, positional ``args`` and keyword ``kwargs``."""

    name: str
    args: tuple[Value, ...] = ()
    kwargs: tuple[tuple[str, Value], ...] = ()

    def __str__(self) -> str:
        parts = [_fmt(a) for a in self.args] + [f"{k}={_fmt(v)}" for k, v in self.kwargs]
        return f"{self.name}({','.join(parts)})" if parts else self.name


def _fmt(v: Value) -> str:
    return ("true" if v else "false") if isinstance(v, bool) else str(v)


def _value(text: str) -> Value:
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.\-]*", t):
        raise ValueError(f"cannot read the value {t!r}")
    return t


def parse_spec(text: str) -> Spec:
    """Parse ``name`` / ``name(a, b, key=value)``. Raises ValueError naming the spec."""
    m = _SPEC.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"feature spec {text!r}: expected name or name(args)")
    name, inner = m.group(1), m.group(2)
    args: list[Value] = []
    kwargs: dict[str, Value] = {}
    if inner is not None and inner.strip():
        for part in inner.split(","):
            km = _KEY.match(part)
            try:
                if km is not None:
                    if km.group(1) in kwargs:
                        raise ValueError(f"keyword {km.group(1)!r} given twice")
                    kwargs[km.group(1)] = _value(km.group(2))
                else:
                    if kwargs:
                        raise ValueError("positional argument after a keyword")
                    args.append(_value(part))
            except ValueError as exc:
                raise ValueError(f"feature spec {text!r}: {exc}") from None
    return Spec(name, tuple(args), tuple(kwargs.items()))


@dataclass(frozen=True)
class _Entry:
    kind: Literal["point", "image"]
    build: Callable[[Spec, PerceptionConfig, int | None], Any]


def _take(spec: Spec, positional: Sequence[str], keywords: Sequence[str]) -> dict[str, Value]:
    """Arguments of ``spec`` by name; errors list what the feature accepts."""
    if len(spec.args) > len(positional):
        want = ", ".join(positional) or "no positional arguments"
        raise ValueError(f"feature spec {spec}: takes {want}, got {len(spec.args)} positional")
    out: dict[str, Value] = dict(zip(positional, spec.args, strict=False))
    for k, v in spec.kwargs:
        if k not in keywords:
            valid = ", ".join(sorted(keywords)) or "none"
            raise ValueError(f"feature spec {spec}: unknown keyword {k!r} (valid: {valid})")
        if k in out:
            raise ValueError(f"feature spec {spec}: {k!r} given twice")
        out[k] = v
    missing = [p for p in positional if p not in out]
    if missing:
        raise ValueError(f"feature spec {spec}: missing {', '.join(missing)}")
    return out


def _int(spec: Spec, name: str, v: Value | None) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"feature spec {spec}: {name} must be an integer (got {v!r})")
    return v


def _float(spec: Spec, name: str, v: Value | None) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"feature spec {spec}: {name} must be a number (got {v!r})")
    return float(v)


def _need_n(spec: Spec, n_points: int | None) -> int:
    if n_points is None:
        raise ValueError(f"feature spec {spec}: needs a fixed number of feedback points (markers)")
    return n_points


def _b_centroid(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    _take(spec, (), ())
    return Centroid(n)


def _b_positions(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    _take(spec, (), ())
    return Positions(_need_n(spec, n))


def _b_midpoints(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    _take(spec, (), ())
    return Midpoints(_need_n(spec, n))


def _b_distance(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    a = _take(spec, ("i", "j"), ())
    i, j = _int(spec, "i", a["i"]), _int(spec, "j", a["j"])
    assert i is not None and j is not None  # required positionals
    return Distance(i, j, n)


def _b_distances(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    _take(spec, (), ())
    return Distances(_need_n(spec, n))


def _b_surface_variation(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    a = _take(spec, (), ("k", "radius", "per_point"))
    per_point = a.get("per_point", False)
    if not isinstance(per_point, bool):
        raise ValueError(f"feature spec {spec}: per_point must be true or false")
    return SurfaceVariation(
        k=_int(spec, "k", a.get("k", cfg.points.neighbours_k)),
        radius=_float(spec, "radius", a.get("radius")),
        per_point=per_point,
        n_points=n,
    )


def _b_fpfh(spec: Spec, cfg: PerceptionConfig, n: int | None) -> PointFeature:
    a = _take(spec, (), ("bins", "k", "radius"))
    return ExtendedFpfh(
        bins=_int(spec, "bins", a.get("bins", 135)) or 0,
        k=_int(spec, "k", a.get("k", cfg.points.normal_k)),
        radius=_float(spec, "radius", a.get("radius")),
        viewpoint_m=cfg.points.normal_viewpoint_m,
        n_points=n,
    )


def _section_overrides(spec: Spec, section: Any) -> Any:
    """``section`` with the spec's keywords replacing its scalar fields."""
    scalar = {
        f.name: getattr(section, f.name)
        for f in dataclasses.fields(section)
        if isinstance(getattr(section, f.name), int | float | str | bool)
    }
    a = _take(spec, (), tuple(scalar))
    changes: dict[str, Any] = {}
    for k, v in a.items():
        old = scalar[k]
        if isinstance(old, bool) != isinstance(v, bool) or (
            isinstance(old, str) != isinstance(v, str)
        ):
            raise ValueError(f"feature spec {spec}: {k} must be like {old!r} (got {v!r})")
        if isinstance(old, int) and not isinstance(old, bool) and not isinstance(v, int):
            raise ValueError(f"feature spec {spec}: {k} must be an integer (got {v!r})")
        changes[k] = float(v) if isinstance(old, float) else v
    return dataclasses.replace(section, **changes)


def _b_how(spec: Spec, cfg: PerceptionConfig, n: int | None) -> ImageFeature:
    h = _section_overrides(spec, cfg.how)
    return HowFeature(
        width_px=cfg.width_px,
        height_px=cfg.height_px,
        scale=cfg.working_scale,
        wavelengths_px=h.wavelengths_px,
        orientations=h.orientations,
        sigma_per_wavelength=h.sigma_per_wavelength,
        gamma=h.gamma,
        phase_rad=h.phase_rad,
        response=h.response,
        grid_cells_px=h.grid_cells_px,
        pyramid=h.pyramid,
    )


def _b_hog(spec: Spec, cfg: PerceptionConfig, n: int | None) -> ImageFeature:
    h = _section_overrides(spec, cfg.hog)
    return HogFeature(
        cfg.width_px, cfg.height_px, cfg.working_scale, h.cell_px, h.block_cells, h.bins
    )


def _b_color_hist(spec: Spec, cfg: PerceptionConfig, n: int | None) -> ImageFeature:
    h = _section_overrides(spec, cfg.color_hist)
    return ColorHistFeature(h.bins)


FEATURES: dict[str, _Entry] = {
    "centroid": _Entry("point", _b_centroid),
    "positions": _Entry("point", _b_positions),
    "midpoints": _Entry("point", _b_midpoints),
    "distance": _Entry("point", _b_distance),
    "distances": _Entry("point", _b_distances),
    "surface_variation": _Entry("point", _b_surface_variation),
    "fpfh": _Entry("point", _b_fpfh),
    "how": _Entry("image", _b_how),
    "hog": _Entry("image", _b_hog),
    "color_hist": _Entry("image", _b_color_hist),
}


def make_segmenter(cfg: PerceptionConfig) -> Segmenter | None:
    """The segmenter the config asks for (None: no segmentation)."""
    s = cfg.segmentation
    if s.method == "colour_gmm":
        return ColourGmmSegmenter(components=s.gmm_components, levels=s.colour_levels)
    if s.method == "background_gmm":
        return BackgroundGmmSegmenter(
            history=s.mog2_history,
            var_threshold=s.mog2_var_threshold,
            learning_rate=s.mog2_learning_rate,
            min_background_frames=s.mog2_min_background_frames,
        )
    return None


class FeatureSet:
    """Extractors composed in spec order into one ``dim``-vector.

    ``slices[spec]`` is where each part lies in the vector; ``preparer`` is the shared
    image stage (its segmenter is fitted through it); ``needs_points`` / ``needs_image``
    say what :meth:`extract` must be given.
    """

    def __init__(
        self,
        specs: Sequence[Spec],
        extractors: Sequence[PointFeature | ImageFeature],
        kinds: Sequence[str],
        preparer: ImagePreparer | None,
    ) -> None:
        self.specs = tuple(specs)
        self.names = tuple(str(s) for s in specs)
        self.extractors = tuple(extractors)
        self._kinds = tuple(kinds)
        self.preparer = preparer
        self.needs_points = "point" in self._kinds
        self.needs_image = "image" in self._kinds
        self.slices: dict[str, slice] = {}
        off = 0
        for name, ex in zip(self.names, self.extractors, strict=True):
            self.slices[name] = slice(off, off + ex.dim)
            off += ex.dim
        self.dim = off

    def extract(
        self,
        points: np.ndarray | None = None,
        valid: np.ndarray | None = None,
        rgb: np.ndarray | None = None,
        depth: np.ndarray | None = None,
    ) -> FeatureResult:
        """The composed vector. ``points`` (N, 3) [m] and ``valid`` (N,) for point features;
        ``rgb`` (H, W, 3) uint8 (and ``depth`` (H, W) [m]) for image features."""
        image = None
        if self.needs_image:
            if rgb is None:
                return FeatureResult.invalid("no camera frame given to image features")
            assert self.preparer is not None
            image, why = self.preparer.prepare(rgb, depth)
            if image is None:
                return FeatureResult.invalid(why)
        if self.needs_points and points is None:
            return FeatureResult.invalid("no feedback points given to point features")
        out = np.empty(self.dim)
        for name, ex, kind in zip(self.names, self.extractors, self._kinds, strict=True):
            if kind == "image":
                assert image is not None
                r = ex(image)  # type: ignore[call-arg,arg-type]
            else:
                r = ex(points, valid)  # type: ignore[call-arg,arg-type]
            if not r.valid or r.values is None:
                return FeatureResult.invalid(
                    r.reason if r.reason.startswith(name.split("(")[0]) else f"{name}: {r.reason}"
                )
            if r.values.shape != (ex.dim,):
                return FeatureResult.invalid(
                    f"{name}: produced {r.values.shape}, expected ({ex.dim},)"
                )
            out[self.slices[name]] = r.values
        return FeatureResult.ok(out)


def build_feature_set(
    cfg: PerceptionConfig,
    specs: Sequence[str] | None = None,
    n_points: int | None | Literal["markers"] = "markers",
    segmenter: Segmenter | None = None,
) -> FeatureSet:
    """Build the extractors of ``specs`` (default ``cfg.features``).

    ``n_points``: the number of feedback points; ``"markers"`` (default) = one per marker
    colour; None = clouds of any size (then ``positions``, ``distances`` and per-point
    surface variation are refused). ``segmenter`` overrides the config's. Raises
    ValueError on an unknown name or a bad argument, listing what is valid.
    """
    n = len(cfg.markers.colours_rgb) if n_points == "markers" else n_points
    parsed = [parse_spec(s) for s in (cfg.features if specs is None else specs)]
    if not parsed:
        raise ValueError("no feature specs given")
    names = [str(p) for p in parsed]
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise ValueError(f"feature spec {dup[0]} appears twice")
    extractors = []
    kinds = []
    for p in parsed:
        entry = FEATURES.get(p.name)
        if entry is None:
            raise ValueError(f"unknown feature {p.name!r} (valid: {', '.join(sorted(FEATURES))})")
        try:
            extractors.append(entry.build(p, cfg, n))
        except ValueError as exc:
            text = str(exc)
            raise ValueError(
                text if text.startswith("feature spec") else f"feature spec {p}: {text}"
            ) from None
        kinds.append(entry.kind)
    preparer = None
    if "image" in kinds:
        seg = segmenter if segmenter is not None else make_segmenter(cfg)
        preparer = ImagePreparer(
            cfg.width_px,
            cfg.height_px,
            cfg.working_scale,
            seg,
            cfg.segmentation.min_foreground_fraction,
        )
    return FeatureSet(parsed, extractors, kinds, preparer)
