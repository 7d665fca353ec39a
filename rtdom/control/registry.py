"""The controller registry: ``ControllerConfig.name`` → a constructed :class:`Controller`.

``make_controller(cfg, feature_dim, action_dim)`` is what the daemon calls once at start-up
(not in the loop). An unknown name raises :class:`UnknownControllerError` listing the valid
names; :data:`ControllerName` in :mod:`rtdom.control.config` must list the same names. The
offline controllers ("forest", "dictionary") read their model file here and refuse one whose
dimensions differ from the daemon's (:class:`~rtdom.control.modelfile.ModelFileError` for an
unusable file, ValueError naming the dimension otherwise).
"""

from __future__ import annotations

from collections.abc import Callable

from rtdom.control.base import Controller
from rtdom.control.config import ControllerConfig
from rtdom.control.dictionary import load_dictionary_controller
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.control.forest import load_forest_controller
from rtdom.control.jacobian import AdaptiveJacobianController
from rtdom.control.linear import LinearServoController

__all__ = ["CONTROLLERS", "UnknownControllerError", "controller_names", "make_controller"]

#: ``factory(cfg, feature_dim, action_dim) -> Controller``
ControllerFactory = Callable[[ControllerConfig, int, int], Controller]


class UnknownControllerError(ValueError):
    """A controller name that is not in the registry."""


def _make_fogpr(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    c = cfg.fogpr
    gp = FOGPR(
        feature_dim,
        action_dim,
        max_size=c.max_size,
        sigma_rbf=c.sigma_rbf,
        sigma_n=c.sigma_n,
        signal_std=c.signal_std_m,
        mean=c.mean,
        mean_rate=c.mean_rate,
        mean_damping=c.mean_damping,
        mean_init_gain=c.mean_init_gain,
        residual=c.residual and c.residual_map == "inverse",
        method=c.method,
        refresh_every=c.refresh_every,
        check_every=c.check_every,
        drift_tol=c.drift_tol,
    )
    return FOGPRController(
        feature_dim,
        action_dim,
        eta=cfg.eta,
        max_step_m=cfg.max_step_m,
        exploration_scale_m=c.exploration_scale_m,
        seed=c.seed,
        gp=gp,
        zero_anchor=c.zero_anchor,
        input_scaling=c.input_scaling,
        query_clip=c.query_clip,
        freeze_after=c.freeze_after,
        min_progress=c.min_progress,
        residual_progress=c.residual_progress,
        residual_map=c.residual_map if c.residual else "inverse",
        residual_target=c.residual_target,
        lag_ticks=c.lag_ticks,
    )


def _make_jacobian(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    c = cfg.jacobian
    return AdaptiveJacobianController(
        feature_dim,
        action_dim,
        eta=cfg.eta,
        max_step_m=cfg.max_step_m,
        gain=c.gain,
        damping=c.damping,
        epsilon=c.epsilon,
        min_step_m=c.min_step_m,
        init_gain=c.init_gain,
    )


def _make_linear(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    return LinearServoController(
        feature_dim, action_dim, eta=cfg.eta, max_step_m=cfg.max_step_m, gain=cfg.linear.gain
    )


def _make_forest(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    c = cfg.forest
    if not c.model_path:
        raise ValueError("controller.forest.model_path: required for the forest controller")
    return load_forest_controller(
        c.model_path,
        feature_dim,
        action_dim,
        max_step_m=cfg.max_step_m,
        task=c.task or None,
        gain=c.gain,
    )


def _make_dictionary(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    c = cfg.dictionary
    if not c.model_path:
        raise ValueError("controller.dictionary.model_path: required for the dictionary controller")
    return load_dictionary_controller(
        c.model_path,
        feature_dim,
        action_dim,
        eta=cfg.eta,
        max_step_m=cfg.max_step_m,
        sparsity=c.sparsity,
        max_iter=c.max_iter,
        tol=c.tol,
    )


#: Registered controllers by name.
CONTROLLERS: dict[str, ControllerFactory] = {
    "dictionary": _make_dictionary,
    "fogpr": _make_fogpr,
    "forest": _make_forest,
    "jacobian": _make_jacobian,
    "linear": _make_linear,
}


def controller_names() -> tuple[str, ...]:
    """The registered names, sorted."""
    return tuple(sorted(CONTROLLERS))


def make_controller(cfg: ControllerConfig, feature_dim: int, action_dim: int) -> Controller:
    """Build the controller ``cfg.name`` for ``feature_dim`` features and ``action_dim`` outputs."""
    factory = CONTROLLERS.get(cfg.name)
    if factory is None:
        raise UnknownControllerError(
            f"controller.name: unknown controller {cfg.name!r} "
            f"(valid names: {', '.join(controller_names())})"
        )
    if feature_dim < 1:
        raise ValueError(f"feature_dim: must be >= 1 (got {feature_dim})")
    if action_dim < 1:
        raise ValueError(f"action_dim: must be >= 1 (got {action_dim})")
    return factory(cfg, feature_dim, action_dim)
