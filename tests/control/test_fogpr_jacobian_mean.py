"""FO-GPR with the adaptive Jacobian as its mean function (issue 12, round 2).

The properties the design rests on (:mod:`rtdom.control.fogpr`, mean = "jacobian"): where the
GP has no data FO-GPR *is* the adaptive Jacobian servo; where it has data it is an exact GP
on the residual ``δr − m(δs)``; the Jacobian's inverse is damped relative to ``‖Ĵ‖_F`` in the
GP's standardised units, so the law does not depend on the features' units. Pure and
deterministic: a smooth nonlinear plant stands in for the object.
"""

from __future__ import annotations

import numpy as np
import pytest
from linear_plant import ETA, J_TRUE, MAX_STEP_M, D, P, noisy_progress, wandering_pairs
from scipy.spatial.distance import cdist

from rtdom.control.config import ControllerConfig
from rtdom.control.fogpr import DEFAULT_MEAN_DAMPING, FOGPR, FOGPRController
from rtdom.control.jacobian import AdaptiveJacobianController, BroydenJacobian
from rtdom.control.registry import make_controller
from rtdom.control.standard_gpr import StandardGPR
from rtdom.schema import ConfigError, build


def plant(r_m: np.ndarray, units: np.ndarray | None = None) -> np.ndarray:
    """Features of the gripper configuration ``r_m`` (6,) [m]: linear plus a bend term, with
    feature ``j`` reported in units ``units[j]`` times the base ones."""
    s = J_TRUE @ r_m
    s[2] += 4.0 * (r_m[0] - r_m[3]) ** 2  # sag as the grippers approach
    s[3] += 3.0 * float(r_m[2] - r_m[5]) * float(r_m[0] - r_m[3])
    return s if units is None else s * units


def random_pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs (δs, δr) of this file's plant (:func:`linear_plant.wandering_pairs`)."""
    return wandering_pairs(plant, n, seed)


def closed_loop(c, ticks: int, goal_r_m: np.ndarray, units=None) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    """Servo the plant from rest toward the features of ``goal_r_m``; the commanded δr per tick
    (each one learned from, as the daemon's loop does)."""
    r = np.zeros(P)
    goal = plant(goal_r_m, units)
    c.reset(goal)
    out = []
    for _ in range(ticks):
        s = plant(r, units)
        dr = c.act(s).dr
        out.append(dr)
        r = r + dr
        c.learn(plant(r, units) - s, dr)
    return out


def fogpr(**kw: object) -> FOGPRController:
    """FO-GPR with the Jacobian mean, no exploration unless asked (kw: FOGPR's or the
    controller's arguments)."""
    gp_keys = {"residual", "sigma_rbf", "signal_std", "sigma_n", "mean_damping", "max_size"}
    gp_keys |= {"initial_jacobian", "mean_init_gain"}
    gp_kw = {k: v for k, v in kw.items() if k in gp_keys}
    c_kw = {k: v for k, v in kw.items() if k not in gp_keys}
    gp = FOGPR(D, P, mean="jacobian", **gp_kw)  # type: ignore[arg-type]
    return FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, gp=gp, **c_kw)  # type: ignore[arg-type]


def jacobian(rho: float = DEFAULT_MEAN_DAMPING) -> AdaptiveJacobianController:
    """The adaptive Jacobian servo with FO-GPR's relative damping (and no absolute part)."""
    return AdaptiveJacobianController(
        D, P, eta=ETA, max_step_m=MAX_STEP_M, damping=0.0, relative_damping=rho
    )


GOALS = [
    np.array([0.03, -0.01, 0.02, -0.02, 0.01, 0.0]),
    np.array([-0.01, 0.0, -0.03, 0.04, 0.0, 0.02]),
]


@pytest.mark.parametrize("goal_r", GOALS)
def test_without_gp_data_fogpr_is_the_adaptive_jacobian_servo(goal_r: np.ndarray) -> None:
    """Mean only (the GP keeps no points): the same commands as the Jacobian servo, bit for
    bit, over a whole closed-loop episode in which both learn — the zero anchor included."""
    a = closed_loop(fogpr(residual=False, zero_anchor=True), 150, goal_r)
    b = closed_loop(jacobian(), 150, goal_r)
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert np.linalg.norm(a[-1]) < 1e-4  # and it converged (the comparison is not vacuous)


def test_far_from_the_data_fogpr_is_the_jacobian_servo() -> None:
    """With the GP on, a query whose kernel to every retained point underflows gets the
    Jacobian's command exactly (with the zero anchor, minus the residual at 0, μ(0))."""
    S, R = random_pairs(60, seed=1)
    s, goal = np.zeros(D), np.array([0.0, 0.0, 0.0, 9.0])  # q 0.9 away: k = exp(-4000) = 0
    for anchor in (False, True):
        gp = FOGPR(D, P, mean="jacobian", sigma_rbf=0.01, signal_std=0.003)
        # No saturation (max step 1 km): compare the laws themselves.
        c = FOGPRController(D, P, eta=ETA, max_step_m=1e3, gp=gp, zero_anchor=anchor)
        j = AdaptiveJacobianController(
            D, P, eta=ETA, max_step_m=1e3, damping=0.0, relative_damping=DEFAULT_MEAN_DAMPING
        )
        for ds, dr in zip(S, R, strict=True):
            c.learn(ds, dr)
            j.learn(ds, dr)
        assert gp.size == 60
        np.testing.assert_array_equal(gp.jacobian, j.jacobian)  # type: ignore[arg-type]
        mu0 = np.zeros(P)
        gp.predict(np.zeros(D), out=mu0)
        assert np.linalg.norm(mu0) > 0.0  # the GP has data near 0
        got = c.act(s, goal)
        want = j.act(s, goal).dr - (mu0 if anchor else 0.0)
        np.testing.assert_array_equal(got.dr, want)
        assert got.variance == 1.0


@pytest.mark.parametrize("scaled", [False, True])
def test_the_residual_gp_is_an_exact_gp_on_dr_minus_the_mean(scaled: bool) -> None:
    """μ(x) = m(x) + k(x)ᵀ(σ_f²K + σ_n²I)⁻¹(Y − m(S)), var = 1 − kᵀA⁻¹k/σ_f², with m the
    Jacobian's current damped inverse and the kernel on the (optionally scaled) inputs."""
    sf, sn, ell = 0.003, 0.001, 0.01
    gp = FOGPR(D, P, max_size=80, sigma_rbf=ell, sigma_n=sn, signal_std=sf, mean="jacobian")
    S, R = random_pairs(50, seed=2)
    ref = BroydenJacobian(D, P, damping=0.0, relative_damping=DEFAULT_MEAN_DAMPING)
    for ds, dr in zip(S, R, strict=True):
        gp.update(ds, dr)
        ref.update(ds, dr)
    c = np.ones(D)
    if scaled:
        c = np.sqrt(np.mean(S**2, axis=0)) * np.array([1.0, 2.0, 0.5, 1e-3])
        gp.set_input_scale(c)
        ell = gp.sigma_rbf  # now in units of c
    np.testing.assert_allclose(gp.jacobian, ref.J, rtol=1e-12, atol=1e-15)  # type: ignore[arg-type]
    # The mean: the damped inverse of Ĵ in the GP's input units (the relative damping's).
    Js = ref.J / c[:, None]
    lam2 = (DEFAULT_MEAN_DAMPING**2) * float(np.sum(Js**2))
    Ws = np.linalg.solve(Js.T @ Js + lam2 * np.eye(P), Js.T)
    np.testing.assert_allclose(gp.weights, Ws / c, rtol=1e-9, atol=1e-12)
    X = S / c
    Z = R - X @ Ws.T  # residual targets of the exact GP
    A = sf**2 * np.exp(-cdist(X, X, "sqeuclidean") / (2 * ell**2)) + sn**2 * np.eye(len(X))
    for x_raw in (S[7] * 0.6 + S[9] * 0.5, np.zeros(D), 3.0 * S[11]):
        x = x_raw / c
        k = sf**2 * np.exp(-cdist(X, x[None], "sqeuclidean")[:, 0] / (2 * ell**2))
        mean_ref = Ws @ x + k @ np.linalg.solve(A, Z)
        var_ref = 1.0 - k @ np.linalg.solve(A, k) / sf**2
        mean, var = gp.predict(x_raw)
        np.testing.assert_allclose(mean, mean_ref, rtol=1e-8, atol=1e-13)
        assert var == pytest.approx(var_ref, rel=1e-6, abs=1e-12)


def test_the_baseline_gpr_has_the_same_jacobian_mean() -> None:
    """StandardGPR (the benchmark's exact GP) with mean = "jacobian" agrees with FO-GPR."""
    a = FOGPR(D, P, max_size=100, sigma_rbf=0.01, mean="jacobian")
    b = StandardGPR(D, P, sigma_rbf=0.01, mean="jacobian")
    S, R = random_pairs(40, seed=3)
    for ds, dr in zip(S, R, strict=True):
        a.update(ds, dr)
        b.update(ds, dr)
    np.testing.assert_allclose(a.weights, b.weights, rtol=1e-12)
    x = 0.5 * (S[2] + S[3])
    np.testing.assert_allclose(a.predict(x)[0], b.predict(x)[0], rtol=1e-7, atol=1e-12)


def _episode_in_units(units: np.ndarray, scaling: str) -> np.ndarray:
    """The commands of one closed-loop episode with the features in ``units``."""
    c = fogpr(
        initial_jacobian=0.8 * np.eye(D, P) * units[:, None],  # the same Ĵ, in these units
        sigma_rbf=1.0 if scaling == "per_feature" else 0.01,
        signal_std=0.003,
        input_scaling=scaling,
        zero_anchor=True,
        exploration_scale_m=0.0005,
        seed=3,
    )
    ds, dr = random_pairs(1, seed=6)  # the first pair sets the scale (before it there is none)
    c.learn(ds[0] * units, dr[0])
    out = np.array(closed_loop(c, 120, GOALS[0], units))
    assert c.gp.size == 121 and np.linalg.norm(out[-1]) < 1e-3  # it converged
    return out


def test_the_scaled_law_does_not_depend_on_a_features_units() -> None:
    """Per-feature standardisation + relative damping: the same physical episode measured in
    other feature units (×1000 for the shape feature, ×0.01 for one coordinate) commands the
    same δr, GP residual and exploration included, to rounding (amplified by the closed
    loop: 10 nm against mm steps). In raw units it does not (kernel distances and damping
    both see the units)."""
    base, other = np.ones(D), np.array([1.0, 0.01, 1.0, 1000.0])
    a = _episode_in_units(base, "per_feature")
    b = _episode_in_units(other, "per_feature")
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-8)
    raw_a, raw_b = _episode_in_units(base, "none"), _episode_in_units(other, "none")
    assert np.abs(raw_b - raw_a).max() > 1e-4


def test_relative_damping_is_unit_free_and_absolute_damping_is_not() -> None:
    """Features in units 1000× larger: the relative law's W is exactly 1000× smaller (the same
    commands); an absolute λ means far less damping in the larger units."""
    rng = np.random.default_rng(4)
    J = rng.normal(0.0, 0.5, (D, P))
    J[3] *= 1e-3  # a nearly invisible feature: where the damping matters
    for rho, lam, free in ((0.05, 0.0, True), (0.0, 0.05, False)):
        one, big = BroydenJacobian(D, P, damping=lam, relative_damping=rho), None
        big = BroydenJacobian(D, P, damping=lam, relative_damping=rho)
        one.J[...] = J
        big.J[...] = 1e3 * J
        W1, W2 = np.zeros((P, D)), np.zeros((P, D))
        assert one.solve(W1) and big.solve(W2)
        same = np.allclose(1e3 * W2, W1, rtol=1e-9, atol=0.0)
        assert same is free


def test_jacobian_servo_law_is_the_damped_pseudo_inverse() -> None:
    """The servo's refactored law (W formed in learn, one product in act) is the textbook
    δr = (ĴᵀĴ + λ²I)⁻¹Ĵᵀ·η(s* − s), with λ² = damping² + (ρ‖Ĵ‖_F)²."""
    S, R = random_pairs(30, seed=5)
    for lam, rho in ((1e-3, 0.0), (0.0, 0.02), (0.01, 0.05)):
        c = AdaptiveJacobianController(
            D, P, eta=ETA, max_step_m=10.0, damping=lam, relative_damping=rho
        )
        for ds, dr in zip(S, R, strict=True):
            c.learn(ds, dr)
        J = c.jacobian
        e = np.array([0.01, -0.02, 0.005, 0.003])
        lam2 = lam**2 + rho**2 * float(np.sum(J**2))
        want = np.linalg.solve(J.T @ J + lam2 * np.eye(P), J.T @ (ETA * e))
        np.testing.assert_allclose(c.act(np.zeros(D), e).dr, want, rtol=1e-9, atol=1e-15)


def test_undamped_singular_jacobian_holds() -> None:
    c = AdaptiveJacobianController(
        D, P, eta=ETA, max_step_m=MAX_STEP_M, damping=0.0, initial_jacobian=np.zeros((D, P))
    )
    a = c.act(np.zeros(D), np.ones(D))
    assert a.source.value == "hold" and not a.dr.any()


def test_registry_builds_the_jacobian_mean_from_config() -> None:
    cfg = build(
        ControllerConfig,
        {"fogpr": {"mean": "jacobian", "mean_damping": 0.01, "mean_init_gain": 2.0}},
    )
    c = make_controller(cfg, D, P)
    assert isinstance(c, FOGPRController) and c.gp.jacobian_model is not None
    m = c.gp.jacobian_model
    assert (m.gain, m.damping, m.relative_damping) == (0.5, 0.0, 0.01)
    np.testing.assert_array_equal(c.gp.jacobian, 2.0 * np.eye(D, P))  # type: ignore[arg-type]
    off = make_controller(build(ControllerConfig, {"fogpr": {"residual": False}}), D, P)
    assert isinstance(off, FOGPRController) and not off.gp.residual


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"mean": "broyden"}, "controller.fogpr.mean"),
        ({"mean_damping": -0.1}, "controller.fogpr.mean_damping"),
        ({"mean": "jacobian", "mean_init_gain": 0.0}, "controller.fogpr.mean_init_gain"),
        ({"residual": "no"}, "controller.fogpr.residual"),
    ],
)
def test_jacobian_mean_fields_are_validated(table: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        build(ControllerConfig, {"fogpr": table}, prefix="controller")


def test_constructor_names_bad_arguments() -> None:
    with pytest.raises(ValueError, match="mean_damping"):
        FOGPR(D, P, mean="jacobian", mean_damping=-1.0)
    with pytest.raises(ValueError, match="initial_jacobian"):
        FOGPR(D, P, mean="jacobian", initial_jacobian=np.zeros((P, D)))
    with pytest.raises(ValueError, match="relative_damping"):
        AdaptiveJacobianController(D, P, eta=ETA, max_step_m=MAX_STEP_M, relative_damping=-1.0)


def _jacobian_gp_of_20_pairs() -> FOGPR:
    """A Jacobian-mean FOGPR that has learned 20 pairs of the plant (the residual tests)."""
    gp = FOGPR(D, P, mean="jacobian", sigma_rbf=0.01)
    S, R = random_pairs(20, seed=7)
    for ds, dr in zip(S, R, strict=True):
        gp.update(ds, dr)
    return gp


def test_min_progress_keeps_the_residual_from_undoing_the_mean() -> None:
    """A residual that cancels the Jacobian's command (the near-goal stall: the GP learned
    that small feature changes need no motion) is cut back until the Jacobian-predicted
    progress is min_progress of the mean's own; a residual that helps is left alone."""
    gp = _jacobian_gp_of_20_pairs()
    q = np.array([0.002, -0.001, 0.001, 0.0005])
    J, W = gp.jacobian, gp.weights
    assert J is not None
    m = W @ q
    progress = lambda dr: float(q @ J @ dr)  # noqa: E731  (unscaled units: scale is 1 here)
    assert progress(m) > 0.0
    for rho, kappa in (
        (-0.9 * m, 0.5),
        (-1.5 * m + np.array([0.0, 0.0, 0.0, 0.0, 1e-3, 0.0]), 0.25),
    ):
        mu = m + rho
        assert gp.limit_residual(q, mu, kappa)
        assert progress(mu) == pytest.approx(kappa * progress(m), rel=1e-9)
        alpha = np.linalg.lstsq(rho[:, None], mu - m, rcond=None)[0][0]
        np.testing.assert_allclose(mu, m + alpha * rho, rtol=1e-9, atol=1e-15)  # along ρ
    helpful = m + 0.3 * m + np.array([1e-4, 0.0, 0.0, 0.0, 0.0, -1e-4])
    mu = helpful.copy()
    assert not gp.limit_residual(q, mu, 0.5)
    np.testing.assert_array_equal(mu, helpful)
    assert not FOGPR(D, P, mean="linear").limit_residual(q, mu, 0.5)  # Jacobian mean only


def test_min_progress_is_counted_and_validated() -> None:
    cfg = build(ControllerConfig, {"fogpr": {"mean": "jacobian", "min_progress": 0.5}})
    c = make_controller(cfg, D, P)
    assert isinstance(c, FOGPRController) and c.min_progress == 0.5
    with pytest.raises(ConfigError, match=r"controller\.fogpr\.min_progress"):
        build(ControllerConfig, {"fogpr": {"min_progress": 1.5}}, prefix="controller")
    with pytest.raises(ValueError, match="min_progress"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, min_progress=-0.1)


def test_neutral_residual_keeps_the_means_progress_and_the_gps_redirection() -> None:
    """Issue 12, round 3: 'neutral' removes exactly the residual's component along the
    Jacobian-predicted progress g = Ĵᵀq, whether it cuts the progress (the attenuated inverse
    fit cancelling the mean) or adds to it; every component orthogonal to g is kept."""
    gp = _jacobian_gp_of_20_pairs()
    q = np.array([0.002, -0.001, 0.001, 0.0005])
    J, W = gp.jacobian, gp.weights
    assert J is not None
    m, g = W @ q, J.T @ q
    progress = lambda dr: float(g @ dr)  # noqa: E731  (unscaled units: scale is 1 here)
    assert progress(m) > 0.0
    side = np.array([1e-3, -2e-3, 0.0, 5e-4, 0.0, 1e-3])
    side -= (g @ side) / (g @ g) * g  # progress-neutral: the GP's redirection
    for along in (-0.9, -1.5, 0.3):
        mu = m + along * m + side
        assert gp.neutralise_residual(q, mu)
        assert progress(mu) == pytest.approx(progress(m), rel=1e-9)
        np.testing.assert_allclose(mu - m, side + along * (m - (g @ m) / (g @ g) * g), atol=1e-15)
    mu = m + side  # no progress component: unchanged (to rounding)
    gp.neutralise_residual(q, mu)
    np.testing.assert_allclose(mu, m + side, atol=1e-15)
    assert not FOGPR(D, P, mean="linear").neutralise_residual(q, mu)  # Jacobian mean only


def test_the_neutral_controller_commands_the_means_progress() -> None:
    """FO-GPR from the config (input scaling on) with residual_progress = 'neutral': learning
    pairs whose δs carries a response the tick's δr does not explain (noise), the inverse GP
    is attenuated and its residual cuts the command; the 'neutral' command has the Jacobian
    mean's predicted progress exactly, 'limit' with min_progress = 0.5 less, and the shipped
    'limit' (min_progress = 1, issue 12 round 7) at least the mean's."""
    S, R = random_pairs(80, seed=3)
    made = {}
    tables = {
        "neutral": {"fogpr": {"residual_progress": "neutral"}},
        "half": {"fogpr": {"min_progress": 0.5}},
        "shipped": {},
    }
    for name, table in tables.items():
        c, got, want = noisy_progress(table, S, R, noise_seed=5)
        assert c.residual_progress == ("neutral" if name == "neutral" else "limit")
        made[name] = (got, want)
    got, want = made["neutral"]
    assert want > 0.0 and got == pytest.approx(want, rel=1e-6)
    got, want = made["half"]
    assert got < 0.9 * want  # the attenuated residual cut the progress there
    got, want = made["shipped"]
    assert got >= want * (1.0 - 1e-9)  # the guard at 1: no cut at all
    with pytest.raises(ValueError, match="residual_progress"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, residual_progress="half")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"controller\.fogpr\.residual_progress"):
        build(ControllerConfig, {"fogpr": {"residual_progress": "half"}}, prefix="controller")
