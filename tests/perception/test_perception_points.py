"""Exact tests of the manual point features: centroid, positions, distances, surface
variation (plane and sphere patch), normals and the extended FPFH."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtdom.perception.points import (
    Centroid,
    Distance,
    Distances,
    ExtendedFpfh,
    Midpoints,
    Positions,
    SurfaceVariation,
    estimate_normals,
    neighbourhoods,
    pair_features,
    surface_variation,
)

PLANE_TOL = 1e-9  # issue: surface variation 0 on a plane within 1e-9


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _tilted_plane(n_side: int = 7, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Grid points on a plane through (0.4, 0.1, 0.3) m with a random tilt; and its normal."""
    g = np.linspace(-0.1, 0.1, n_side)
    x, y = np.meshgrid(g, g)
    local = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    local += np.random.default_rng(seed).uniform(-0.004, 0.004, local.shape) * [1, 1, 0]
    R = _rotation(seed)
    return local @ R.T + np.array([0.4, 0.1, 0.3]), R[:, 2]


def test_centroid_of_known_points() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
    r = Centroid()(p)
    assert r.valid and r.reason == ""
    np.testing.assert_allclose(r.values, [0.25, 0.5, 0.75], atol=1e-15)
    # Only the observed points count.
    r = Centroid()(p, np.array([True, True, False, False]))
    np.testing.assert_allclose(r.values, [0.5, 0.0, 0.0], atol=1e-15)


def test_centroid_invalid_inputs_give_reasons_never_nan() -> None:
    c = Centroid(n_points=4)
    cases = {
        "empty": np.zeros((0, 3)),
        "shape": np.zeros((4, 2)),
        "dtype": np.zeros((4, 3), dtype=np.int64),
        "count": np.zeros((3, 3)),
    }
    for what, p in cases.items():
        r = c(p)
        assert not r.valid and r.values is None and r.reason.startswith("centroid"), what
    r = c(np.zeros((4, 3)), np.zeros(4, dtype=bool))
    assert not r.valid and "no feedback point is observed" in r.reason
    p = np.zeros((4, 3))
    p[2, 1] = np.nan
    r = c(p)
    assert not r.valid and "[2]" in r.reason
    # An invalid point that is NaN but masked out does not matter.
    r = c(p, np.array([True, True, False, True]))
    assert r.valid and np.all(np.isfinite(r.values))


def test_positions_and_distances_on_known_points() -> None:
    p = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    r = Positions(3)(p)
    np.testing.assert_array_equal(r.values, p.reshape(-1))
    assert Positions(3).dim == 9
    d = Distance(0, 1, 3)(p)
    assert d.valid and d.values.tolist() == [25.0]  # squared distance (paper eq. distance) [m²]
    r = Distances(3)(p)
    assert Distances(3).dim == 3
    np.testing.assert_allclose(r.values, [25.0, 4.0, 29.0])  # (0,1), (0,2), (1,2)


def test_midpoints_are_the_centres_of_consecutive_pairs() -> None:
    p = np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 0.0], [1.0, 0.0, 1.0], [3.0, 0.0, 3.0]])
    m = Midpoints(4)
    assert m.dim == 6
    np.testing.assert_array_equal(m(p).values, [1.0, 1.0, 0.0, 2.0, 0.0, 2.0])
    assert not m(p, np.array([True, True, False, True])).valid
    with pytest.raises(ValueError, match="even"):
        Midpoints(3)


def test_distance_needs_both_points_observed() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    r = Distance(0, 1, 3)(p, np.array([True, False, True]))
    assert not r.valid and "feedback point 1" in r.reason
    assert Distance(0, 2, 3)(p, np.array([True, False, True])).valid
    assert not Positions(3)(p, np.array([True, False, True])).valid
    with pytest.raises(ValueError, match="index 3"):
        Distance(0, 3, 3)
    with pytest.raises(ValueError, match="different"):
        Distance(1, 1)


def test_surface_variation_is_zero_on_a_plane() -> None:
    p, _ = _tilted_plane()
    sigma, ok = surface_variation(p, k=8)
    assert ok.all()
    assert np.max(sigma) < PLANE_TOL
    r = SurfaceVariation(k=8)(p)
    assert r.valid and r.values.shape == (1,) and r.values[0] < PLANE_TOL
    r = SurfaceVariation(radius=0.05)(p)
    assert r.valid and r.values[0] < PLANE_TOL


def test_surface_variation_on_a_sphere_ring_is_the_exact_value() -> None:
    # The pole of a sphere of radius R and n points on the ring at polar angle t: the
    # pole's k = n + 1 neighbourhood is exactly these points, with an analytic covariance.
    R, t, n = 0.2, math.radians(25.0), 6
    phi = 2 * math.pi * np.arange(n) / n
    ring = np.stack(
        [R * math.sin(t) * np.cos(phi), R * math.sin(t) * np.sin(phi), np.full(n, R * math.cos(t))],
        1,
    )
    far = np.array([[0.0, 0.0, -R]])  # a point that is nobody's near neighbour of the pole
    pts = np.vstack([[0.0, 0.0, R], ring, far]) @ _rotation(5).T
    zbar = R * (1 + n * math.cos(t)) / (n + 1)
    var_z = ((R - zbar) ** 2 + n * (R * math.cos(t) - zbar) ** 2) / (n + 1)
    var_x = R**2 * math.sin(t) ** 2 * (n / 2) / (n + 1)
    lam = sorted([var_z, var_x, var_x])
    expected = lam[0] / sum(lam)
    sigma, ok = surface_variation(pts, k=n + 1)
    assert ok[0]
    assert sigma[0] == pytest.approx(expected, rel=1e-12)


def test_surface_variation_on_a_sphere_cap_matches_the_continuous_value() -> None:
    # Uniform area on a cap of half-angle a: u = cos(polar) is uniform on [cos a, 1] and
    # σ = (1 − c) / (9 + 3c), c = cos a. The sphere is sampled (stratified in u and in
    # azimuth) beyond the cap, and the radius neighbourhood of the pole (chord
    # 2R sin(a/2)) must select exactly the cap.
    R, a = 0.3, math.radians(30.0)
    c = math.cos(a)
    expected = (1 - c) / (9 + 3 * c)
    n_in, n_phi = 40, 24
    du = (1 - c) / n_in
    u_in = c + du * (np.arange(n_in) + 0.5)
    u_out = c - du * (np.arange(n_in // 2) + 0.5)
    u = np.concatenate([u_in, u_out])
    phi = 2 * math.pi * (np.arange(n_phi) + 0.5) / n_phi
    uu, pp = np.meshgrid(u, phi)
    s = np.sqrt(1 - uu**2)
    pts = R * np.stack([(s * np.cos(pp)).ravel(), (s * np.sin(pp)).ravel(), uu.ravel()], 1)
    cloud = np.vstack([[0.0, 0.0, R], pts])
    nbr = neighbourhoods(cloud, radius=2 * R * math.sin(a / 2))[0]
    assert len(nbr) == n_in * n_phi + 1  # the cap and the pole itself
    sigma, ok = surface_variation(cloud, radius=2 * R * math.sin(a / 2))
    assert ok[0]
    assert sigma[0] == pytest.approx(expected, rel=4e-3)  # the pole adds 1 point in 961
    # The cap alone through the extractor (k = all points): only the stratification's
    # 1/n² remains.
    cap = pts[uu.ravel() > c]
    r = SurfaceVariation(k=cap.shape[0])(cap)
    assert r.values[0] == pytest.approx(expected, rel=1e-3)


def test_degenerate_neighbourhoods_are_invalid_with_reason() -> None:
    same = np.tile([[0.1, 0.2, 0.3]], (6, 1))
    r = SurfaceVariation(k=4)(same)
    assert not r.valid and "degenerate" in r.reason
    assert not SurfaceVariation(k=4)(same[:2]).valid
    line = np.stack([np.linspace(0, 1, 8), np.zeros(8), np.zeros(8)], 1)
    r = ExtendedFpfh(k=4)(line)
    assert not r.valid and "normal" in r.reason


def test_normals_are_consistent_toward_the_viewpoint() -> None:
    # Points on a sphere cap seen from outside: every normal is the outward radius.
    rng = np.random.default_rng(0)
    d = rng.normal(size=(300, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 0.2 * d
    normals, ok = estimate_normals(pts, np.array([0.0, 0.0, 2.0]), k=12)
    assert ok.all()
    cos = np.einsum("ij,ij->i", normals, d)
    assert cos.min() > 0.95
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)


def test_pair_features_match_the_darboux_frame_definition() -> None:
    p1, n1 = np.zeros(3), np.array([0.0, 0.0, 1.0])
    p2 = np.array([[1.0, 0.0, 0.0]])
    n2 = np.array([[0.0, math.sin(0.3), math.cos(0.3)]])  # tilted about the line p1→p2
    f1, f2, f3, f4, ok = pair_features(p1, n1, p2, n2)
    assert ok[0] and f4[0] == pytest.approx(1.0)
    # u = n1, v = (p2 − p1) × u = (0, −1, 0), w = u × v = (1, 0, 0).
    assert f2[0] == pytest.approx(-math.sin(0.3))  # α = v · n2
    assert f3[0] == pytest.approx(0.0)  # φ = u · (p2 − p1) / d
    assert f1[0] == pytest.approx(0.0)  # θ = atan2(w · n2, u · n2)


def test_fpfh_of_a_plane_falls_in_one_bin_per_angle() -> None:
    p, normal = _tilted_plane(n_side=9)
    view = p.mean(axis=0) + 2.0 * normal
    f = ExtendedFpfh(bins=135, k=8, viewpoint_m=tuple(view))
    r = f(p)
    assert r.valid and r.values.shape == (135,) and f.dim == 135
    for j in range(3):
        h = r.values[45 * j : 45 * (j + 1)]
        assert np.count_nonzero(h) == 1, j
        assert h[22] == pytest.approx(1.0)  # θ = α = φ = 0 is the middle bin of 45
    # A curved surface spreads over several bins.
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3))
    d[:, 2] = np.abs(d[:, 2]) + 1.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = ExtendedFpfh(bins=135, k=10, viewpoint_m=(0.0, 0.0, 2.0))(0.2 * d)
    assert r.valid and np.count_nonzero(r.values[45:90]) > 3
    np.testing.assert_allclose([r.values[45 * j : 45 * (j + 1)].sum() for j in range(3)], 1.0)


def test_feature_constructors_reject_bad_parameters() -> None:
    with pytest.raises(ValueError, match="multiple of 3"):
        ExtendedFpfh(bins=100)
    with pytest.raises(ValueError, match="k must be"):
        SurfaceVariation(k=2)
    with pytest.raises(ValueError, match="per_point"):
        SurfaceVariation(per_point=True)
    with pytest.raises(ValueError, match="n_points"):
        Positions(0)


def test_bad_validity_masks_and_nan_points_are_reasons_not_crashes() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.1]])
    wrong = np.array([1, 1, 1, 1])  # not bool
    short = np.array([True, True])
    features = [
        Centroid(4),
        Positions(4),
        Distance(0, 1, 4),
        Distances(4),
        SurfaceVariation(k=4),
        SurfaceVariation(k=4, per_point=True, n_points=4),
        ExtendedFpfh(k=4),
    ]
    for f in features:
        for mask in (wrong, short):
            r = f(p, mask)  # type: ignore[arg-type]
            assert not r.valid and "valid must be a bool array" in r.reason, type(f).__name__
        q = p.copy()
        q[1, 2] = np.inf
        r = f(q)
        assert not r.valid and r.values is None and "not finite" in r.reason, type(f).__name__
    # Per-point surface variation needs every point; the mean does not.
    some = np.array([True, True, True, False])
    assert not SurfaceVariation(k=4, per_point=True, n_points=4)(p, some).valid
    assert SurfaceVariation(k=4)(p, some).valid
