"""Manual features of the object's 3-D feedback points (paper, "Feature extraction: manual design").

All points are (N, 3) float [m] in one frame (the robot base frame in rtdom); a per-point
``valid`` mask (an occluded marker is invalid) selects the observed ones. The features:

* :class:`Centroid` c = (p_1 + … + p_K) / K over the observed points, 3-D [m];
* :class:`Midpoints` ρ = [(p_1 + p_2)ᵀ/2 … ], 3N/2-D [m]: the centres of consecutive pairs
  of points (a hole marked at two diagonal corners); needs every point observed;
* :class:`Positions` ρ = [p_1ᵀ … p_Nᵀ], 3N-D [m]; needs every point observed;
* :class:`Distance` d = ‖p_i − p_j‖² [m²] (the paper's squared distance) and
  :class:`Distances` for every pair i < j, in the order (0,1), (0,2), …, (1,2), …;
* :class:`SurfaceVariation` σ = λ0 / (λ0 + λ1 + λ2) of the covariance of each point's
  neighbourhood (eigenvalues λ0 ≤ λ1 ≤ λ2), as the mean over the points (1-D, the plastic
  sheet's feature) or per point (N-D);
* :class:`ExtendedFpfh`, the extended FPFH of VFH (Rusu et al. 2010): histograms of the
  pair angles between the centroid with its normal and every point with its normal.

Neighbourhoods (:func:`neighbourhoods`): the ``k`` nearest points of the cloud *including
the point itself* (``k`` is clipped to the number of observed points, so ``k ≥ N`` gives
the whole cloud), or every point within ``radius`` [m] (the point itself included).
Normals (:func:`estimate_normals`): local PCA, the eigenvector of the smallest eigenvalue
of the neighbourhood covariance, turned toward a viewpoint (the camera position in the
points' frame) so the orientation is consistent across the cloud.

Runs in the perception process once per frame; for marker clouds (N ≤ ~50) each feature
costs microseconds to a few hundred microseconds.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from rtdom.perception.base import FeatureResult, check_points

__all__ = [
    "Centroid",
    "Distance",
    "Distances",
    "ExtendedFpfh",
    "Midpoints",
    "Positions",
    "SurfaceVariation",
    "estimate_normals",
    "extended_fpfh",
    "neighbourhoods",
    "pair_features",
    "surface_variation",
]

#: A neighbourhood whose covariance trace is below this is a single point repeated [m²].
DEGENERATE_TRACE_M2 = 1e-18
#: A neighbourhood whose middle eigenvalue is below this fraction of the trace is a line:
#: its normal is undefined.
COLLINEAR_RATIO = 1e-12


def _valid_mask(valid: np.ndarray | None, n: int) -> tuple[np.ndarray | None, str]:
    """The (n,) bool mask (None = all observed), or None and why it is unusable."""
    if valid is None:
        return np.ones(n, dtype=bool), ""
    v = np.asarray(valid)
    if v.shape != (n,) or v.dtype != np.bool_:
        return None, f"valid must be a bool array of shape ({n},), got {v.dtype} {v.shape}"
    return v, ""


def _select(
    points: np.ndarray, valid: np.ndarray | None, n_expected: int | None
) -> tuple[np.ndarray | None, str]:
    """The observed points as float64, or None and the reason they cannot be used."""
    why = check_points(points, n_expected)
    if why:
        return None, why
    v, why = _valid_mask(valid, points.shape[0])
    if v is None:
        return None, why
    if not v.any():
        return None, "no feedback point is observed (all marked invalid)"
    finite = np.all(np.isfinite(points), axis=1)
    bad = np.flatnonzero(v & ~finite)
    if bad.size:
        return None, f"feedback points {bad.tolist()} are not finite (NaN or inf)"
    return np.asarray(points[v], dtype=np.float64), ""


def _select_all(
    points: np.ndarray, valid: np.ndarray | None, n_expected: int | None
) -> tuple[np.ndarray | None, str]:
    """All points as float64 when every one is observed and finite; else None and why."""
    why = check_points(points, n_expected)
    if why:
        return None, why
    v, why = _valid_mask(valid, points.shape[0])
    if v is None:
        return None, why
    if not v.all():
        return None, f"feedback points {np.flatnonzero(~v).tolist()} are not observed"
    return _select(points, None, n_expected)


def neighbourhoods(
    points: np.ndarray, k: int | None = None, radius: float | None = None
) -> list[np.ndarray]:
    """Index arrays of each point's neighbourhood (the point itself included).

    Exactly one of ``k`` (nearest points, clipped to N) or ``radius`` [m] is given.
    """
    if (k is None) == (radius is None):
        raise ValueError("neighbourhoods: give exactly one of k or radius")
    n = points.shape[0]
    tree = cKDTree(points)
    if k is not None:
        kk = min(int(k), n)
        _, idx = tree.query(points, k=kk)
        idx = np.asarray(idx).reshape(n, kk)
        return [idx[i] for i in range(n)]
    lists = tree.query_ball_point(points, r=float(radius))  # type: ignore[arg-type]
    return [np.asarray(sorted(li), dtype=np.intp) for li in lists]


def _covariances(points: np.ndarray, nbrs: list[np.ndarray]) -> np.ndarray:
    """(N, 3, 3) covariance of each neighbourhood (population covariance, 1/|nbr|) [m²]."""
    n = len(nbrs)
    sizes = {len(a) for a in nbrs}
    if len(sizes) == 1:
        # Equal sizes (the k-nearest case): one batched computation.
        q = points[np.stack(nbrs)]  # (N, k, 3)
        q = q - q.mean(axis=1, keepdims=True)
        return np.einsum("nki,nkj->nij", q, q) / q.shape[1]  # type: ignore[no-any-return]
    cov = np.empty((n, 3, 3))
    for i, a in enumerate(nbrs):
        q = points[a] - points[a].mean(axis=0)
        cov[i] = q.T @ q / max(len(a), 1)
    return cov


def surface_variation(
    points: np.ndarray, k: int | None = None, radius: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-point surface variation σ = λ0 / (λ0 + λ1 + λ2) and a mask of usable points.

    ``points`` (N, 3) finite float64 [m]. A point is unusable (mask False, σ = 0) when its
    neighbourhood has fewer than 3 points or all of them coincide. σ is dimensionless,
    0 on a plane and at most 1/3.
    """
    nbrs = neighbourhoods(points, k=k, radius=radius)
    cov = _covariances(points, nbrs)
    lam = np.linalg.eigvalsh(cov)  # ascending: λ0 ≤ λ1 ≤ λ2
    lam = np.clip(lam, 0.0, None)  # rounding can give -1e-20 on a plane
    trace = lam.sum(axis=1)
    sizes = np.array([len(a) for a in nbrs])
    ok = (sizes >= 3) & (trace > DEGENERATE_TRACE_M2)
    sigma = np.zeros(points.shape[0])
    sigma[ok] = lam[ok, 0] / trace[ok]
    return sigma, ok


def estimate_normals(
    points: np.ndarray,
    viewpoint_m: np.ndarray,
    k: int | None = None,
    radius: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals by local PCA, turned toward ``viewpoint_m`` (3,) [m], and a usable mask.

    A point's normal is the eigenvector of the smallest eigenvalue of its neighbourhood's
    covariance, flipped so that n · (viewpoint − p) ≥ 0. A point whose neighbourhood has
    fewer than 3 points, coincident points or collinear points has no normal (mask False,
    normal 0).
    """
    nbrs = neighbourhoods(points, k=k, radius=radius)
    cov = _covariances(points, nbrs)
    lam, vec = np.linalg.eigh(cov)
    normals = vec[:, :, 0].copy()
    trace = np.clip(lam, 0.0, None).sum(axis=1)
    sizes = np.array([len(a) for a in nbrs])
    ok = (sizes >= 3) & (trace > DEGENERATE_TRACE_M2) & (lam[:, 1] > COLLINEAR_RATIO * trace)
    to_view = np.asarray(viewpoint_m, dtype=np.float64).reshape(1, 3) - points
    flip = np.einsum("ij,ij->i", normals, to_view) < 0.0
    normals[flip] *= -1.0
    normals[~ok] = 0.0
    return normals, ok


def pair_features(
    p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCL's ``computePairFeatures`` between one source (p1, n1) and many targets (p2, n2).

    ``p1``, ``n1`` (3,); ``p2``, ``n2`` (M, 3); normals unit. Returns ``(f1, f2, f3, f4, ok)``
    for each target: f1 = θ = atan2(w·n2, u·n2) ∈ [−π, π] [rad], f2 = α = v·n2 ∈ [−1, 1],
    f3 = φ = u·(p2 − p1)/d ∈ [−1, 1], f4 = d = ‖p2 − p1‖ [m], in the Darboux frame
    u = n1, v = (p2 − p1)/d × u, w = u × v. As in PCL, source and target swap roles when
    the target's normal makes the smaller angle with the connecting line, so the frame is
    unique. ``ok`` is False where d = 0 or the line is parallel to the source normal.
    """
    dp = p2 - p1[None, :]
    f4 = np.linalg.norm(dp, axis=1)
    safe = np.where(f4 > 0.0, f4, 1.0)
    a1 = dp @ n1 / safe
    a2 = np.einsum("ij,ij->i", n2, dp) / safe
    swap = np.arccos(np.clip(np.abs(a1), 0.0, 1.0)) > np.arccos(np.clip(np.abs(a2), 0.0, 1.0))
    u = np.where(swap[:, None], n2, n1[None, :])
    other = np.where(swap[:, None], n1[None, :], n2)
    line = np.where(swap[:, None], -dp, dp)
    f3 = np.where(swap, -a2, a1)
    v = np.cross(line, u)
    vn = np.linalg.norm(v, axis=1)
    ok = (f4 > 0.0) & (vn > 1e-12 * safe)
    v = v / np.where(vn > 0.0, vn, 1.0)[:, None]
    w = np.cross(u, v)
    f2 = np.einsum("ij,ij->i", v, other)
    f1 = np.arctan2(np.einsum("ij,ij->i", w, other), np.einsum("ij,ij->i", u, other))
    return f1, f2, f3, f4, ok


def extended_fpfh(
    points: np.ndarray, normals: np.ndarray, bins_per_feature: int
) -> tuple[np.ndarray | None, str]:
    """The extended FPFH of VFH: three ``bins_per_feature`` histograms, concatenated.

    Source: the cloud's centroid with the normalised mean of the normals; targets: every
    point with its normal (:func:`pair_features`). Histograms of f1 = θ over [−π, π],
    f2 = α over [−1, 1] and f3 = φ over [−1, 1] (bins of equal width, values on the upper
    edge go to the last bin, as in PCL), each normalised to sum 1 (the fraction of the
    contributing points; PCL scales to 100). The distance feature f4 is not used: the
    paper's 135-D towel feature is 3 × 45 angle bins. Returns (None, reason) when no point
    contributes or the normals cancel out.
    """
    c = points.mean(axis=0)
    nc = normals.mean(axis=0)
    norm = float(np.linalg.norm(nc))
    if norm < 1e-9:
        return None, "the normals cancel out: no centroid normal (check the normal viewpoint)"
    nc = nc / norm
    f1, f2, f3, _, ok = pair_features(c, nc, points, normals)
    m = int(np.count_nonzero(ok))
    if m == 0:
        return None, "no point gives a defined angle to the centroid (all on the centroid normal)"
    b = bins_per_feature
    out = np.zeros(3 * b)
    for j, (f, lo, hi) in enumerate(((f1, -math.pi, math.pi), (f2, -1.0, 1.0), (f3, -1.0, 1.0))):
        idx = np.floor(b * (f[ok] - lo) / (hi - lo)).astype(np.intp)
        np.clip(idx, 0, b - 1, out=idx)
        out[j * b : (j + 1) * b] = np.bincount(idx, minlength=b) / m
    return out, ""


class Centroid:
    """c = mean of the observed feedback points, 3-D [m] (paper eq. centroid)."""

    name = "centroid"

    def __init__(self, n_points: int | None = None) -> None:
        self.n_points = n_points
        self.dim = 3

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        p, why = _select(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"centroid: {why}")
        return FeatureResult.ok(p.mean(axis=0))


class Positions:
    """ρ = stacked positions of all N feedback points, 3N-D [m]; every point must be observed."""

    name = "positions"

    def __init__(self, n_points: int) -> None:
        if n_points < 1:
            raise ValueError(
                f"n_points: positions needs the number of feedback points (got {n_points})"
            )
        self.n_points = n_points
        self.dim = 3 * n_points

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        p, why = _select_all(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"positions: {why}")
        return FeatureResult.ok(p.reshape(-1))


class Midpoints:
    """ρ = the midpoints of feedback points (1, 2), (3, 4), …, 3N/2-D [m].

    The paper's peg-in-hole feature is the hole centres' positions; a hole's centre is no
    point of the fabric, so each hole carries markers on two diagonal corners and its centre
    is their midpoint. Every point must be observed; N must be even.
    """

    name = "midpoints"

    def __init__(self, n_points: int) -> None:
        if n_points < 2 or n_points % 2:
            raise ValueError(
                f"n_points: midpoints needs an even number of feedback points (got {n_points})"
            )
        self.n_points = n_points
        self.dim = 3 * (n_points // 2)

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        p, why = _select_all(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"midpoints: {why}")
        return FeatureResult.ok(0.5 * (p[0::2] + p[1::2]).reshape(-1))


class Distance:
    """d = ‖p_i − p_j‖² between feedback points i and j, 1-D [m²] (paper eq. distance)."""

    name = "distance"

    def __init__(self, i: int, j: int, n_points: int | None = None) -> None:
        if i < 0 or j < 0 or i == j:
            raise ValueError(
                f"distance: i and j must be two different point indices >= 0 (got {i}, {j})"
            )
        if n_points is not None and max(i, j) >= n_points:
            raise ValueError(
                f"distance: index {max(i, j)} out of range for {n_points} feedback points"
            )
        self.i, self.j = i, j
        self.n_points = n_points
        self.dim = 1

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        why = check_points(points, self.n_points)
        if not why and max(self.i, self.j) >= points.shape[0]:
            why = f"point {max(self.i, self.j)} requested but only {points.shape[0]} given"
        if not why:
            v, why = _valid_mask(valid, points.shape[0])
            if v is not None:
                pair = [k for k in (self.i, self.j) if not v[k]]
                if pair:
                    why = f"feedback point {pair[0]} is not observed"
                else:
                    bad = [k for k in (self.i, self.j) if not np.all(np.isfinite(points[k]))]
                    if bad:
                        why = f"feedback point {bad[0]} is not finite (NaN or inf)"
        if why:
            return FeatureResult.invalid(f"distance({self.i},{self.j}): {why}")
        d = np.asarray(points[self.i], dtype=np.float64) - np.asarray(
            points[self.j], dtype=np.float64
        )
        return FeatureResult.ok(np.array([d @ d]))


class Distances:
    """Squared distances of every pair i < j, N(N−1)/2-D [m²], pairs in lexicographic order."""

    name = "distances"

    def __init__(self, n_points: int) -> None:
        if n_points < 2:
            raise ValueError(
                f"n_points: distances needs at least 2 feedback points (got {n_points})"
            )
        self.n_points = n_points
        self.dim = n_points * (n_points - 1) // 2
        self._i, self._j = np.triu_indices(n_points, k=1)

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        p, why = _select_all(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"distances: {why}")
        d = p[self._i] - p[self._j]
        return FeatureResult.ok(np.einsum("ij,ij->i", d, d))


class SurfaceVariation:
    """Surface variation σ of each point's neighbourhood (paper eq. variation).

    ``k`` nearest (default 8, clipped to the observed points) or ``radius`` [m];
    ``per_point=False`` gives the mean σ over the usable points (1-D), ``True`` one σ per
    feedback point (N-D, needs ``n_points`` and every point usable).
    """

    name = "surface_variation"

    def __init__(
        self,
        k: int | None = 8,
        radius: float | None = None,
        per_point: bool = False,
        n_points: int | None = None,
    ) -> None:
        if radius is not None:
            k = None
            if not radius > 0.0:
                raise ValueError(f"surface_variation: radius must be > 0 [m] (got {radius})")
        elif k is None or k < 3:
            raise ValueError(f"surface_variation: k must be >= 3 (got {k})")
        if per_point and n_points is None:
            raise ValueError("surface_variation: per_point needs the number of feedback points")
        self.k, self.radius, self.per_point, self.n_points = k, radius, per_point, n_points
        self.dim = n_points if per_point and n_points is not None else 1

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        select = _select_all if self.per_point else _select
        p, why = select(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"surface_variation: {why}")
        if p.shape[0] < 3:
            return FeatureResult.invalid(
                f"surface_variation: needs >= 3 observed points, got {p.shape[0]}"
            )
        sigma, ok = surface_variation(p, k=self.k, radius=self.radius)
        if self.per_point:
            if not np.all(ok):
                bad = np.flatnonzero(~ok).tolist()
                return FeatureResult.invalid(
                    f"surface_variation: degenerate neighbourhood at points {bad}"
                )
            return FeatureResult.ok(sigma)
        if not np.any(ok):
            what = f"radius {self.radius} m" if self.radius is not None else f"k={self.k}"
            return FeatureResult.invalid(
                f"surface_variation: every neighbourhood ({what}) is degenerate (< 3 distinct points)"
            )
        return FeatureResult.ok(np.array([sigma[ok].mean()]))


class ExtendedFpfh:
    """Extended FPFH of VFH, ``bins``-D (3 angle histograms of bins/3 each; 135 for the towel).

    Normals from ``k`` nearest neighbours (or ``radius`` [m]), turned toward ``viewpoint_m``
    (the camera position in the points' frame [m]). Points without a normal are left out.
    """

    name = "fpfh"

    def __init__(
        self,
        bins: int = 135,
        k: int | None = 10,
        radius: float | None = None,
        viewpoint_m: tuple[float, float, float] = (0.0, 0.0, 10.0),
        n_points: int | None = None,
    ) -> None:
        if bins < 3 or bins % 3:
            raise ValueError(f"fpfh: bins must be a positive multiple of 3 (got {bins})")
        if radius is not None:
            k = None
            if not radius > 0.0:
                raise ValueError(f"fpfh: radius must be > 0 [m] (got {radius})")
        elif k is None or k < 3:
            raise ValueError(f"fpfh: k must be >= 3 (got {k})")
        vp = np.asarray(viewpoint_m, dtype=np.float64)
        if vp.shape != (3,) or not np.all(np.isfinite(vp)):
            raise ValueError(f"fpfh: viewpoint_m must be 3 finite numbers (got {viewpoint_m})")
        self.bins, self.k, self.radius, self.viewpoint_m = bins, k, radius, vp
        self.n_points = n_points
        self.dim = bins

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult:
        p, why = _select(points, valid, self.n_points)
        if p is None:
            return FeatureResult.invalid(f"fpfh: {why}")
        if p.shape[0] < 3:
            return FeatureResult.invalid(f"fpfh: needs >= 3 observed points, got {p.shape[0]}")
        normals, ok = estimate_normals(p, self.viewpoint_m, k=self.k, radius=self.radius)
        if not np.any(ok):
            return FeatureResult.invalid(
                "fpfh: no point has a normal (neighbourhoods degenerate or collinear)"
            )
        hist, why = extended_fpfh(p[ok], normals[ok], self.bins // 3)
        if hist is None:
            return FeatureResult.invalid(f"fpfh: {why}")
        return FeatureResult.ok(hist)
