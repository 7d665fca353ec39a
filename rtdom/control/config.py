"""Config section of the controller: which law runs (by registry name) and its parameters.

``[controller]`` in the TOML config. ``name`` picks the controller from
:mod:`rtdom.control.registry`; ``eta`` and ``max_step_m`` are shared by all of them; each
controller reads its own sub-table (``[controller.fogpr]``, ``[controller.jacobian]``,
``[controller.linear]``, ``[controller.forest]``, ``[controller.dictionary]``). Units: features
in the extractor's units, ``δr`` in [m] per tick. The offline controllers (forest, dictionary)
load their model file (:mod:`rtdom.control.modelfile`) when the registry builds them; a
relative ``model_path`` is resolved against the daemon's working directory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rtdom.control.dictionary import DEFAULT_MAX_ITER, DEFAULT_SPARSITY, DEFAULT_TOL
from rtdom.control.fogpr import (
    DEFAULT_CHECK_EVERY,
    DEFAULT_DRIFT_TOL,
    DEFAULT_LAG_TICKS,
    DEFAULT_MEAN_DAMPING,
    DEFAULT_REFRESH_EVERY,
    MIN_SIGMA_N,
    PAPER_MAX_SIZE,
    PAPER_SIGMA_N,
    PAPER_SIGMA_RBF,
    MeanName,
    MethodName,
    ProgressName,
    ResidualMapName,
    ScalingName,
    TargetName,
)
from rtdom.schema import param

__all__ = [
    "ControllerConfig",
    "ControllerName",
    "DictionaryConfig",
    "FOGPRConfig",
    "ForestConfig",
    "JacobianConfig",
    "LinearConfig",
]

#: Names in :data:`rtdom.control.registry.CONTROLLERS` (a test keeps the two in step).
ControllerName = Literal["dictionary", "fogpr", "forest", "jacobian", "linear"]


@dataclass(frozen=True)
class FOGPRConfig:
    """FO-GPR (paper defaults: M = 300, σ_RBF = 0.6, σ_n = 0.001)."""

    max_size: int = param(
        PAPER_MAX_SIZE, "M, the most (δs, δr) pairs the GP keeps (paper: 300)", ge=2, le=5000
    )
    #: rtdom's default differs from the paper's 0.6 on purpose: the GP is queried with
    #: η·(s* − s) and trained on per-tick feature velocities δs, which for rtdom's metre-valued
    #: point features are millimetres. With σ_RBF = 0.6 m every pair of inputs has kernel ≈ 1
    #: and the GP cannot tell directions apart (measured: the lockstep cloth task diverged).
    #: The shipped ``input_scaling = 'per_feature'`` divides δs by each feature's per-tick
    #: RMS change, so σ_RBF = 1 means one typical change whatever the feature's units (issue
    #: 12; with ``input_scaling = 'none'`` 0.01 m was the value for metre features). The
    #: paper's features were in other units; ``FOGPR``'s own default stays the paper's 0.6.
    sigma_rbf: float = param(
        1.0,
        "RBF spread σ_RBF: the kernel length scale, a standard deviation, in the units of the "
        "scaled input δs / c (feature units when input_scaling = 'none'); "
        f"paper: {PAPER_SIGMA_RBF} in its units",
        gt=0.0,
    )
    sigma_n: float = param(
        PAPER_SIGMA_N,
        "observation noise σ_n, a standard deviation; the Gram diagonal adds σ_n² [m]",
        ge=MIN_SIGMA_N,
        le=1.0,
    )
    # 'linear' by default: with a zero mean the GP's answer decays to 0 wherever the query
    # η·(s* − s) leaves the data and the servo stalls (5 of 20 synthetic runs); the linear
    # mean falls back to a learned Jacobian-like map there (0 of 20).
    #: Issue 12: with the unit amplitude (1 m) σ_n = 1 mm is a nugget (σ_n/σ_f)² = 1e-6, so
    #: the GP interpolates every noisy pair and can override its own mean (measured on the
    #: sheet, seed 4: it commanded up while the goal was 5 cm lower and diverged to an error
    #: of 0.33). With the Jacobian mean the GP only corrects the mean's residual, whose scale
    #: is about a millimetre a tick: σ_f = 1 mm (nugget 1) was the fastest of 1, 2 and 5 mm
    #: on the tuning seeds (issue 12, round 2) and never diverged.
    signal_std_m: float = param(
        0.001,
        "σ_f, the kernel's amplitude: prior standard deviation of H's output δr [m] (the "
        "loop's max step); the noise-to-signal ratio σ_n/σ_f sets how closely the GP "
        "follows each pair",
        gt=0.0,
        le=10.0,
    )
    #: Issue 12: 'per_feature' makes the law independent of the features' units (centroid m,
    #: squared distance m², surface variation dimensionless), so one σ_RBF serves every
    #: task. (Round 1 paired it with query_clip = 1, which kept the steps as small as the
    #: data and slowed the cloth and towel; the clip stays off.) With the Jacobian mean the
    #: law becomes unit-independent only as Broyden forgets its initial Ĵ = mean_init_gain·E,
    #: a prior in raw feature units per metre (right in size for metre features).
    input_scaling: ScalingName = param(
        "per_feature",
        "scale of the GP's input δs, learned online from the pairs: 'none' (feature units), "
        "'isotropic' (one scale, the RMS of ‖δs‖) or 'per_feature' (each feature's RMS)",
    )
    #: Issue 12: the query η·(s* − s) is a desired change; at the start of a large goal it
    #: is 10–15× any per-tick δs in the data (in scaled units), where the GP is its prior
    #: and the linear mean extrapolates an unlearned column (measured on the sheet with
    #: scaling but no clip: 2 of 5 goals; with clip 1: 4 of 5).
    query_clip: float = param(
        0.0,
        "limit ‖η·(s* − s)‖ to this multiple of the learned pairs' RMS ‖δs‖ (scaled units) "
        "before querying; 0 = off",
        ge=0.0,
    )
    freeze_after: int = param(
        0,
        "stop learning after this many pairs (an offline GP fitted on an exploration phase, "
        "then frozen); 0 = learn online for ever",
        ge=0,
    )
    #: Issue 12: 'jacobian' by default. The paper calls the adaptive Jacobian "a special
    #: version of our method using the linear mean function"; the LMS-learned linear mean
    #: is an undamped fit of the inverse map and let FO-GPR diverge on the sheet (2 of 6
    #: held-out goals) and lose the cloth (3 of 6), where the Jacobian servo reached 6 and 5.
    #: With the Jacobian's damped inverse as the mean, FO-GPR is the baseline wherever the GP
    #: has no data and corrects it where it has (the module docstring of control/fogpr.py).
    mean: MeanName = param(
        "jacobian",
        "mean function: 'linear' m(δs) = W·δs with W learned online by LMS (paper's choice), "
        "'jacobian' (W the adaptive Jacobian's damped inverse (ĴᵀĴ + λ²I)⁻¹Ĵᵀ of a Broyden Ĵ "
        "learned from the same pairs; the GP models the residual) or 'zero'",
    )
    mean_rate: float = param(
        0.5,
        "normalised step of the mean's update: LMS on W ('linear') or Broyden's γ on Ĵ "
        "('jacobian'); stable in (0, 2)",
        gt=0.0,
        lt=2.0,
    )
    mean_damping: float = param(
        DEFAULT_MEAN_DAMPING,
        "'jacobian' mean: relative damping ρ of its inverse, λ = ρ·‖Ĵ‖_F with Ĵ in the GP's "
        "input units (dimensionless)",
        ge=0.0,
        le=1.0,
    )
    mean_init_gain: float = param(
        1.0, "'jacobian' mean: initial Ĵ = mean_init_gain·E [feature units per m]"
    )
    #: Issue 12, round 2: near the goal the GP learned that small feature changes need no
    #: motion and its residual cancelled the mean (the sheet stalled at 0.005 for 500 ticks,
    #: below the step at which the loop learns, so for good). κ = 0.5 took the sheet's
    #: tuning seeds from 7/8 to 8/8 and changed neither the towel nor the cloth (0.25 and
    #: 0.8 measured the same).
    #: Issue 12, round 7 (session 8): 1, the residual may redirect the step and add progress
    #: but never take any of the Jacobian-predicted progress away. Round 3's cause (the
    #: inverse fit is attenuated by regression dilution, so its residual learns that less
    #: motion is needed than the unattenuated forward Ĵ predicts) says the cut is the bias,
    #: not information. On new tuning seeds 300–339, 3 exploration draws each, against 0.5:
    #: sheet 117/120, t50 2.07 s against 113/120, 2.37 s; towel 120/120 both, 1.13–1.25
    #: against 1.12–1.23 s; cloth 112/120 against 116/120, t50 6.00 / 4.47 s against 6.27 /
    #: 4.57 s (two 20-seed halves), paired with the Jacobian +0.03 / 0.00 s against +0.20 (sheet)
    #: and +0.10 s (cloth, 320–339) (README, round 7).
    min_progress: float = param(
        1.0,
        "'jacobian' mean: the GP's residual may not cut the Jacobian-predicted progress toward "
        "the goal below this fraction of the mean's own (0 = off, 1 = never against it)",
        ge=0.0,
        le=1.0,
    )
    #: Issue 12, round 3 (``tools/fogpr_attenuation.py``, sheet tuning seeds): with the
    #: query in the data the residual shrank the sheet's command to a median 0.54–0.56 of
    #: the mean's and the 0.5 guard fired on 60–85 % of those ticks; the pairs' inverse
    #: residual along the mean was −0.70 and −0.28 of it (seeds 206, 200), and Ĵ_fwd·H_inv
    #: had eigenvalues down to 0.04 and 0.00 instead of 1: the inverse regression is
    #: attenuated by the part of δs that the tick's δr does not explain (the sheet responds
    #: over about three ticks: forward R² 0.39 → 0.88 on one feature with δr of t−2..t).
    #: 'neutral' keeps the mean's (forward, unattenuated) progress and the GP's redirection.
    #: It stays off: held out, it took the sheet from 19/20 to 20/20 but its median time
    #: went 3.13 → 3.15 s, still behind the Jacobian's 2.22 s (README, "What made FO-GPR win
    #: where it lost"), so it did not fix what it was made for.
    residual_progress: ProgressName = param(
        "limit",
        "'jacobian' mean: 'limit' applies min_progress; 'neutral' removes the GP residual's "
        "component along the Jacobian-predicted progress (the step's progress is the mean's, "
        "the GP only redirects it; min_progress unused)",
    )
    #: Issue 12, round 4: 'forward' fits the residual on δr ↦ δs (the direction Broyden's Ĵ
    #: is fitted in, not attenuated by the sheet's lagged response) and inverts Ĵ·δr + g(δr)
    #: by one Newton step. Tuning seeds (tools/eval_tuning.py): sheet 24/24 t50 2.23 s (the
    #: default 2.15 s), towel 24/24 1.25 s (1.30 s), cloth 23/24 7.77 s (5.33 s), so it stays
    #: an option and was not run on the held-out seeds (README, "What made FO-GPR win ...").
    residual_map: ResidualMapName = param(
        "inverse",
        "'jacobian' mean: which map the GP's residual is fitted on: 'inverse' (δs ↦ δr, the "
        "paper's H; residual δr − W·δs) or 'forward' (δr ↦ δs; residual δs − Ĵ·δr, the "
        "command one Newton step on Ĵ·δr + g(δr) = η·(s* − s) from the Jacobian's)",
    )
    #: Issue 12, round 5: the round-3 cause is that δs_t holds the sheet's delayed answer to
    #: earlier commands, which δr_t does not explain; 'lag_filtered' pairs δs_t with the
    #: command it answers, Σ a_k δr_{t−k}, the weights fitted online on δs ≈ Σ a_k Ĵ·δr_{t−k}
    #: (clipped ≥ 0, sum 1: a weighted average of recent commands; ≈ the tick's own command
    #: for an object that answers within the tick). The mean keeps the tick's own pair.
    #: Not the default: on the sheet's tuning seeds (tools/eval_tuning.py) it made 22/24, t50
    #: 2.77 s (the default 24/24, 2.15 s, and 22–24/24, 2.15–2.80 s over exploration draws),
    #: cloth 21/24 (23/24): in closed loop the commands are nearly collinear, so the weights
    #: are poorly identified and land on corners (README, round 5).
    residual_target: TargetName = param(
        "command",
        "'jacobian' mean, inverse map: the δr the residual GP pairs with δs_t: 'command' (the "
        "tick's δr_t, the paper's pair) or 'lag_filtered' (Σ a_k δr_{t−k} over lag_ticks "
        "commands, weights fitted online from δs ≈ Σ a_k Ĵ·δr_{t−k}, clipped at 0, sum 1)",
    )
    lag_ticks: int = param(
        DEFAULT_LAG_TICKS,
        "residual_target = 'lag_filtered': commands in the lag filter (the tick's and the "
        "lag_ticks − 1 before it; the sheet answers over about 3 ticks)",
        ge=1,
        le=30,
    )
    residual: bool = param(
        True,
        "false: the GP keeps no points and FO-GPR is its mean function alone (with mean = "
        "'jacobian', the adaptive Jacobian servo); for studies",
    )
    zero_anchor: bool = param(
        True,
        "command mu(q) - mu(0): no feature change needs no motion (H(0) = 0), so the GP's "
        "residual at 0 is not commanded at the goal",
    )
    #: 0.5 mm: measured in the real-time deployment (towel), 2 mm made the early random walk
    #: carry the towel to the workspace limits in about 1 run in 6 (FO-GPR then recovered
    #: rarely); 0.5 mm reached the goal 6 of 6 times in real time and 8 of 8 in lockstep.
    exploration_scale_m: float = param(
        0.0005,
        "exploration: δr = μ + scale·σ·ξ, ξ ~ N(0, I), σ the dimensionless predictive std; "
        "0 = deterministic mean [m]",
        ge=0.0,
        le=0.1,
    )
    seed: int = param(0, "seed of the exploration generator", ge=0)
    method: MethodName = param(
        "cholesky",
        "Gram representation: 'cholesky' (exact, default) or 'inverse' (paper's explicit "
        "inverse with drift check and refresh)",
    )
    refresh_every: int = param(
        DEFAULT_REFRESH_EVERY, "rebuild the factor from scratch every N updates (0 = never)", ge=0
    )
    check_every: int = param(
        DEFAULT_CHECK_EVERY, "drift check (one row of RᵀR against the kernel) every N updates", ge=1
    )
    drift_tol: float = param(
        DEFAULT_DRIFT_TOL, "refresh when the checked row's |RᵀR − A| exceeds this", gt=0.0, le=1e-3
    )


@dataclass(frozen=True)
class JacobianConfig:
    """Adaptive Jacobian (Navarro-Alarcon et al.): Broyden-type normalised update."""

    gain: float = param(
        0.5, "γ of Ĵ += γ(δs − Ĵδr)δrᵀ/(ε + ‖δr‖²); stable in (0, 2)", gt=0.0, lt=2.0
    )
    damping: float = param(
        1e-3, "λ of the damped pseudo-inverse (ĴᵀĴ + λ²I)⁻¹Ĵᵀ [feature units per m]", ge=0.0
    )
    epsilon: float = param(1e-9, "ε regulariser of the update's normalisation [m²]", gt=0.0)
    min_step_m: float = param(1e-6, "steps shorter than this do not update Ĵ [m]", ge=0.0)
    init_gain: float = param(
        1.0, "initial Ĵ = init_gain·E (E: ones on the diagonal) [feature units per m]"
    )

    def validate(self) -> None:
        if self.init_gain == 0.0:
            raise ValueError("init_gain: must be non-zero (a zero Jacobian never moves)")


@dataclass(frozen=True)
class LinearConfig:
    """Linear visual servo δr = η·G·(s − s*) with G = gain·E (paper's sign convention)."""

    gain: float = param(
        -1.0,
        "scalar of G = gain·E; negative moves features that follow the effector toward the "
        "goal [m per feature unit]",
    )

    def validate(self) -> None:
        if self.gain == 0.0:
            raise ValueError("gain: must be non-zero")


@dataclass(frozen=True)
class ForestConfig:
    """Random-forest controller: a trained model file and how its action becomes ``δr``."""

    model_path: str = param(
        "",
        "forest model file (rtdom-model, kind 'forest'); required when name = 'forest'; a "
        "relative path is resolved against the daemon's working directory, and the file is "
        "checked when the daemon starts (not by config check)",
    )
    task: str = param("", "task of a multi-task model to run; '' = the model's first task")
    gain: float = param(
        1.0,
        "fraction of the predicted displacement (r* − r, or the predicted δr) commanded per "
        "tick, before the max_step_m saturation (dimensionless)",
        gt=0.0,
        le=1.0,
    )


@dataclass(frozen=True)
class DictionaryConfig:
    """Visual feedback dictionary: a dictionary file and its sparse-representation solver."""

    model_path: str = param(
        "", "dictionary file (rtdom-model, kind 'dictionary'); required when name = 'dictionary'"
    )
    sparsity: float = param(
        DEFAULT_SPARSITY,
        "ρ of the L1 weight λ = ρ·‖D_s q‖∞ relative to the query (dimensionless, in (0, 1))",
        gt=0.0,
        lt=1.0,
    )
    max_iter: int = param(
        DEFAULT_MAX_ITER, "active-set iterations at most per sparse solve (bounds act time)", ge=1
    )
    tol: float = param(
        DEFAULT_TOL, "optimality tolerance of the sparse solve, relative to λ", gt=0.0, lt=1.0
    )


@dataclass(frozen=True)
class ControllerConfig:
    """The feature-space controller run by the daemon at the control rate."""

    name: ControllerName = param(
        "fogpr", "controller: 'fogpr', 'jacobian', 'linear', 'forest' or 'dictionary'"
    )
    eta: float = param(
        0.1, "feedback gain η on the feature error s* − s (dimensionless)", gt=0.0, le=2.0
    )
    max_step_m: float = param(
        0.005, "saturation of the per-tick end-effector displacement ‖δr‖ [m]", gt=0.0, le=0.1
    )
    fogpr: FOGPRConfig = param(FOGPRConfig(), "FO-GPR parameters")
    jacobian: JacobianConfig = param(JacobianConfig(), "adaptive Jacobian parameters")
    linear: LinearConfig = param(LinearConfig(), "linear servo parameters")
    forest: ForestConfig = param(ForestConfig(), "random-forest controller parameters")
    dictionary: DictionaryConfig = param(
        DictionaryConfig(), "visual feedback dictionary parameters"
    )

    def validate(self) -> None:
        if self.fogpr.sigma_n / self.fogpr.signal_std_m < MIN_SIGMA_N:
            raise ValueError(
                f"fogpr.sigma_n: must be >= {MIN_SIGMA_N}·signal_std_m "
                f"({self.fogpr.sigma_n} with signal_std_m {self.fogpr.signal_std_m})"
            )
        if self.fogpr.residual_map == "forward" and self.fogpr.mean != "jacobian":
            raise ValueError(
                "fogpr.residual_map: 'forward' needs mean = 'jacobian' (the forward map's "
                f"linear part is its Broyden Ĵ; got mean = {self.fogpr.mean!r})"
            )
        if self.fogpr.residual_target == "lag_filtered" and (
            self.fogpr.mean != "jacobian" or self.fogpr.residual_map != "inverse"
        ):
            raise ValueError(
                "fogpr.residual_target: 'lag_filtered' needs mean = 'jacobian' (its weights are "
                "fitted through the Broyden Ĵ) and residual_map = 'inverse'"
            )
        if self.fogpr.mean == "jacobian" and self.fogpr.mean_init_gain == 0.0:
            raise ValueError(
                "fogpr.mean_init_gain: must be non-zero with mean = 'jacobian' (a zero "
                "Jacobian never moves)"
            )
        if self.fogpr.exploration_scale_m > self.max_step_m:
            raise ValueError(
                "fogpr.exploration_scale_m: must not exceed max_step_m "
                f"({self.fogpr.exploration_scale_m} > {self.max_step_m})"
            )
        if self.name == "forest" and not self.forest.model_path:
            raise ValueError("forest.model_path: required when name = 'forest'")
        if self.name == "dictionary" and not self.dictionary.model_path:
            raise ValueError("dictionary.model_path: required when name = 'dictionary'")
