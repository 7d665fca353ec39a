"""ControllerConfig through rtdom.schema.build, and the registry built from it."""

from __future__ import annotations

import dataclasses
from typing import get_args

import pytest

from rtdom.control.config import ControllerConfig, ControllerName, FOGPRConfig
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.control.jacobian import AdaptiveJacobianController
from rtdom.control.linear import LinearServoController
from rtdom.control.registry import (
    CONTROLLERS,
    UnknownControllerError,
    controller_names,
    make_controller,
)
from rtdom.schema import ConfigError, build, describe


def test_build_from_toml_table() -> None:
    cfg = build(
        ControllerConfig,
        {
            "name": "fogpr",
            "eta": 0.3,
            "max_step_m": 0.004,
            "fogpr": {"max_size": 120, "sigma_n": 0.002, "mean": "linear", "seed": 4},
            "jacobian": {"gain": 1.0},
        },
        source="yumi.toml",
        prefix="controller",
    )
    assert cfg.eta == 0.3 and cfg.fogpr.max_size == 120 and cfg.fogpr.mean == "linear"
    assert cfg.fogpr.sigma_rbf == 1.0  # untouched: the default (scaled input units)
    assert cfg.jacobian.gain == 1.0
    c = make_controller(cfg, 4, 6)
    assert isinstance(c, FOGPRController)
    assert (c.gp.max_size, c.gp.sigma_n, c.gp.mean, c.seed) == (120, 0.002, "linear", 4)
    assert (c.eta, c.max_step_m) == (0.3, 0.004)


def test_defaults_are_the_paper_values() -> None:
    f = FOGPRConfig()
    # M and sigma_n are the paper's; sigma_rbf is in the per-feature scaled input units (see
    # FOGPRConfig), while the FOGPR class keeps the paper's 0.6.
    assert (f.max_size, f.sigma_rbf, f.sigma_n) == (300, 1.0, 0.001)
    assert FOGPR(4, 6).sigma_rbf == 0.6
    assert f.method == "cholesky"
    assert build(ControllerConfig, {}) == ControllerConfig()


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"name": "mpc"}, "controller.name"),
        ({"eta": 0.0}, "controller.eta"),
        ({"fogpr": {"sigma_n": 0.0}}, "controller.fogpr.sigma_n"),
        ({"fogpr": {"max_size": 1}}, "controller.fogpr.max_size"),
        ({"fogpr": {"mean": "quadratic"}}, "controller.fogpr.mean"),
        ({"fogpr": {"method": "qr"}}, "controller.fogpr.method"),
        ({"fogpr": {"exploration_scale_m": 0.01}}, "controller.fogpr.exploration_scale_m"),
        ({"jacobian": {"gain": 2.0}}, "controller.jacobian.gain"),
        ({"jacobian": {"init_gain": 0.0}}, "controller.jacobian.init_gain"),
        ({"linear": {"gain": 0.0}}, "controller.linear.gain"),
        ({"fogpr": {"sigma": 0.6}}, "controller.fogpr.sigma"),
    ],
)
def test_invalid_values_name_the_field(table: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(ControllerConfig, table, source="yumi.toml", prefix="controller")
    assert info.value.field == field
    assert str(info.value).startswith(f"yumi.toml: {field}:")


def test_registry_and_config_list_the_same_names() -> None:
    assert set(get_args(ControllerName)) == set(CONTROLLERS) == set(controller_names())


@pytest.mark.parametrize(
    ("name", "cls"),
    [
        ("fogpr", FOGPRController),
        ("jacobian", AdaptiveJacobianController),
        ("linear", LinearServoController),
    ],
)
def test_make_controller_by_name(name: str, cls: type) -> None:
    c = make_controller(ControllerConfig(name=name), 5, 6)  # type: ignore[arg-type]
    assert isinstance(c, cls) and c.name == name
    assert (c.feature_dim, c.action_dim) == (5, 6)


def test_unknown_name_lists_valid_names() -> None:
    cfg = dataclasses.replace(ControllerConfig(), name="mpc")  # type: ignore[arg-type]
    with pytest.raises(
        UnknownControllerError, match="valid names: dictionary, fogpr, forest, jacobian, linear"
    ):
        make_controller(cfg, 4, 6)


def test_every_field_is_documented() -> None:
    for dotted, _, _, doc in describe(ControllerConfig):
        assert doc, dotted
