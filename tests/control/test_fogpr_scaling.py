"""FO-GPR in the units of the data: kernel amplitude, input standardisation, query clip, freeze.

Issue 12: with the shipped defaults FO-GPR lost to the adaptive Jacobian where a feature's
units differ from the centroid's (the sheet's dimensionless surface variation, the m² of a
squared distance) and where the query η·(s* − s) is far larger than any per-tick δs. These
tests pin the properties the fix rests on; all pure and deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from rtdom.control.config import ControllerConfig, FOGPRConfig
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.control.registry import make_controller
from rtdom.schema import build

D, P = 4, 6
#: A plant δs = J·δr with a feature in units 1000× smaller than the others (like the
#: sheet's surface variation against a centroid in metres).
J = np.array(
    [
        [0.5, 0.0, 0.0, 0.5, 0.0, 0.0],
        [0.0, 0.5, 0.0, 0.0, 0.5, 0.0],
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.5],
        [0.0, 0.4, 0.1, 0.0, -0.4, 0.1],
    ]
)


def pairs(n: int, seed: int = 0, feature_units: np.ndarray | None = None) -> list[tuple]:
    """``n`` pairs (δs, δr) of the plant, δr of a few mm, feature 3 in small units."""
    rng = np.random.default_rng(seed)
    units = np.array([1.0, 1.0, 1.0, 1e-3]) if feature_units is None else feature_units
    out = []
    for _ in range(n):
        dr = rng.normal(0.0, 0.002, P)
        out.append(((J @ dr) * units, dr))
    return out


#: The standardised configuration of issue 12's study (``fogpr_new`` in the log).
SCALED = {
    "mean": "linear",  # the Jacobian mean's initial Ĵ is a prior in raw units (see below)
    "min_progress": 0.0,
    "input_scaling": "per_feature",
    "sigma_rbf": 1.0,
    "signal_std_m": 0.005,
    "query_clip": 1.0,
}


def scaled(feature_dim: int = D, *, explore: bool = True) -> FOGPRController:
    """The controller with online standardisation and the query clip, built by the registry
    from the config (optionally without exploration noise)."""
    table = dict(SCALED) if explore else {**SCALED, "exploration_scale_m": 0.0}
    c = make_controller(build(ControllerConfig, {"fogpr": table}), feature_dim, P)
    assert isinstance(c, FOGPRController)
    return c


def test_signal_std_is_the_kernel_amplitude() -> None:
    """Mean and variance are those of the exact GP with kernel σ_f²·k + σ_n²·I."""
    sf, sn, ell = 0.005, 0.001, 0.01
    gp = FOGPR(D, P, max_size=50, sigma_rbf=ell, sigma_n=sn, signal_std=sf)
    data = pairs(30, seed=1)
    for ds, dr in data:
        gp.update(ds, dr)
    S = np.array([d for d, _ in data])
    Y = np.array([r for _, r in data])
    x = S[3] * 0.7 + S[5] * 0.4
    k = sf**2 * np.exp(-cdist(S, x[None], "sqeuclidean")[:, 0] / (2 * ell**2))
    A = sf**2 * np.exp(-cdist(S, S, "sqeuclidean") / (2 * ell**2)) + sn**2 * np.eye(len(S))
    mean_ref = k @ np.linalg.solve(A, Y)
    var_ref = (sf**2 - k @ np.linalg.solve(A, k)) / sf**2
    mean, var = gp.predict(x)
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-8, atol=1e-12)
    assert var == pytest.approx(var_ref, rel=1e-6, abs=1e-12)


def test_input_scale_changes_units_not_the_mean_function() -> None:
    """Re-expressing the inputs in other units keeps the linear mean the same function of δs."""
    gp = FOGPR(D, P, max_size=40, sigma_rbf=1.0, mean="linear")
    for ds, dr in pairs(20):
        gp.update(ds, dr)
    W = gp.weights
    S0, Y0 = gp.retained()
    gp.set_input_scale(np.array([0.002, 0.002, 0.002, 2e-6]))
    np.testing.assert_allclose(gp.weights, W, rtol=1e-12)
    S1, Y1 = gp.retained()
    np.testing.assert_allclose(S1, S0, rtol=1e-12, atol=1e-18)  # raw inputs are unchanged
    np.testing.assert_array_equal(Y1, Y0)
    with pytest.raises(ValueError, match="scale"):
        gp.set_input_scale(np.array([1.0, 0.0, 1.0, 1.0]))
    np.testing.assert_allclose(gp.weights, W, rtol=1e-12)  # refused: unchanged


def test_scaled_controller_does_not_depend_on_a_features_units() -> None:
    """The same physical situation in other feature units gives the same command.

    The raw-unit configuration does not have this property: in raw units a feature measured
    in m² or in a dimensionless ratio is invisible to the kernel's distance and to the
    mean's normalised step, so the same motion is learned and commanded differently.
    """
    a, b = scaled(), scaled()
    ua = np.array([1.0, 1.0, 1.0, 1e-3])
    ub = np.array([1.0, 1.0, 1.0, 1.0])  # feature 3 in units 1000× larger
    for (dsa, dr), (dsb, _) in zip(pairs(80, 2, ua), pairs(80, 2, ub), strict=True):
        a.learn(dsa, dr)
        b.learn(dsb, dr)
    s = np.zeros(D)
    for e in (np.array([0.004, -0.002, 0.003, 0.002]), np.array([-0.05, 0.02, 0.0, 0.01])):
        ra, rb = a.act(s, e * ua), b.act(s, e * ub)
        np.testing.assert_allclose(ra.dr, rb.dr, rtol=1e-6, atol=1e-12)
        assert ra.variance == pytest.approx(rb.variance, rel=1e-6, abs=1e-12)


def test_scaled_controller_moves_every_feature_toward_its_goal() -> None:
    """On the plant, the commanded δr moves each feature toward the goal, the small-unit one
    included (the sheet's surface variation)."""
    c = scaled(explore=False)
    for ds, dr in pairs(150, 3):
        c.learn(ds, dr)
    units = np.array([1.0, 1.0, 1.0, 1e-3])
    for e in (np.array([0.0, 0.0, 0.0, 0.02]), np.array([0.01, -0.02, 0.005, 0.01])):
        ds = (J @ c.act(np.zeros(D), e * units).dr) * units
        progress = ds * e * units  # > 0 where the feature moved toward its goal
        assert np.all(progress[e != 0.0] > 0.0), (e, ds)


def test_query_beyond_the_data_is_clipped_to_its_range() -> None:
    """A desired change far beyond any learned δs is asked for at the data's scale: errors of
    20× and 2000× the data's size give the same command (the GP knows nothing further)."""
    c = scaled(explore=False)
    for ds, dr in pairs(60, 4):
        c.learn(ds, dr)
    e = np.array([0.02, -0.01, 0.01, 1e-5])
    s = np.zeros(D)
    near, far = c.act(s, 10.0 * e), c.act(s, 1000.0 * e)
    np.testing.assert_allclose(near.dr, far.dr, rtol=1e-9)
    assert np.linalg.norm(far.dr) <= ControllerConfig().max_step_m + 1e-12


def test_freeze_after_stops_learning_until_clear() -> None:
    cfg = build(ControllerConfig, {"fogpr": {"freeze_after": 25, "exploration_scale_m": 0.0}})
    c = make_controller(cfg, D, P)
    assert isinstance(c, FOGPRController)
    data = pairs(40, 5)
    for ds, dr in data[:25]:
        c.learn(ds, dr)
    assert c.frozen and c.pairs == 25 and c.gp.size == 25
    before = c.act(np.zeros(D), np.full(D, 0.003))
    for ds, dr in data[25:]:
        c.learn(ds, dr)
    assert c.gp.size == 25 and c.gp.stats.updates == 25
    np.testing.assert_array_equal(c.act(np.zeros(D), np.full(D, 0.003)).dr, before.dr)
    c.clear()
    assert not c.frozen and c.gp.size == 0
    c.learn(*data[0])
    assert c.gp.size == 1


def test_shipped_fogpr_defaults() -> None:
    """The defaults the suite's table uses (issue 12, round 2): the Jacobian mean with the
    progress guard, per-feature input scaling with σ_RBF = 1, σ_f = 1 mm, no clip, online."""
    f = FOGPRConfig()
    assert (f.input_scaling, f.sigma_rbf, f.query_clip, f.freeze_after) == (
        "per_feature",
        1.0,
        0.0,
        0,
    )
    assert (f.signal_std_m, f.mean, f.min_progress) == (0.001, "jacobian", 1.0)  # issue 12, round 7
    assert f.residual_progress == "limit"  # issue 12, round 3: 'neutral' did not hold out
    assert (f.max_size, f.sigma_n, f.zero_anchor) == (300, 0.001, True)


def test_the_jacobian_means_initial_estimate_is_a_raw_unit_prior() -> None:
    """With the Jacobian mean the law is unit-independent only once Broyden has forgotten its
    initial Ĵ = mean_init_gain·E, which is in raw feature units per metre (a prior: 'each
    feature moves about as far as the grippers'): before any pair, a feature in units 1000×
    larger gets a different command; that is why the unit test above uses the linear mean."""
    table = {**SCALED, "mean": "jacobian", "exploration_scale_m": 0.0}
    a = make_controller(build(ControllerConfig, {"fogpr": table}), D, P)
    b = make_controller(build(ControllerConfig, {"fogpr": table}), D, P)
    e = np.array([0.004, -0.002, 0.003, 0.002])
    ra = a.act(np.zeros(D), e * np.array([1.0, 1.0, 1.0, 1e-3]))
    rb = b.act(np.zeros(D), e)
    assert not np.allclose(ra.dr, rb.dr, rtol=1e-3)


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"input_scaling": "log"}, "controller.fogpr.input_scaling"),
        ({"query_clip": -1.0}, "controller.fogpr.query_clip"),
        ({"freeze_after": -2}, "controller.fogpr.freeze_after"),
        ({"signal_std_m": 0.0}, "controller.fogpr.signal_std_m"),
        ({"signal_std_m": 10.0, "sigma_n": 1e-5}, "controller.fogpr.sigma_n"),
    ],
)
def test_new_fields_are_validated(table: dict[str, object], field: str) -> None:
    from rtdom.schema import ConfigError

    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        build(ControllerConfig, {"fogpr": table}, prefix="controller")
