"""The servo's config section: given explicitly or the top-level config's, never a default."""

from __future__ import annotations

import dataclasses

import pytest

from rtdom.config import Config
from rtdom.runtime.proc_config import ServoConfig
from rtdom.runtime.servo import servo_config_of


def test_servo_config_of_reads_the_top_level_section() -> None:
    cfg = dataclasses.replace(Config(), servo=ServoConfig(rate_hz=125.0))
    assert servo_config_of(cfg) is cfg.servo
    explicit = ServoConfig()
    assert servo_config_of(cfg, explicit) is explicit


def test_a_missing_servo_section_is_an_error_naming_it() -> None:
    """No silent fall-back to defaults: a servo runs only on settings someone chose."""
    cfg = dataclasses.replace(Config(), servo=None)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"cfg\.servo: must be a ServoConfig \(got NoneType\)"):
        servo_config_of(cfg)
    with pytest.raises(TypeError, match=r"servo_cfg: must be a ServoConfig \(got dict\)"):
        servo_config_of(Config(), {})  # type: ignore[arg-type]
