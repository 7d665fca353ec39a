"""Config loading: every shipped TOML validates; broken configs are refused with a reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rtdom.config import Config, ConfigError, load, loads

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
SHIPPED = sorted(CONFIG_DIR.glob("*.toml"))


def test_configs_folder_is_not_empty() -> None:
    assert len(SHIPPED) >= 4


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_config_loads(path: Path) -> None:
    cfg = load(path)
    assert isinstance(cfg, Config)


def test_default_is_the_simulated_towel_task() -> None:
    cfg = load(None)
    assert cfg.world.object == "towel" and cfg.controller.name == "fogpr"
    assert cfg.world.substeps * cfg.world.physics_dt_s == pytest.approx(cfg.world.control_period_s)


@pytest.mark.parametrize(
    ("text", "field", "words"),
    [
        ("[world]\nphysics_rate_hz = 500.0", "world.control_rate_hz", "integer multiple"),
        ("[world]\nbogus = 1", "world.bogus", "unknown key"),
        ("[world.camera]\nwidth_px = 'wide'", "world.camera.width_px", "integer"),
        ("[world.camera]\nwidth_px = 1.5", "world.camera.width_px", "integer"),
        ("[world]\nobject = 'rope'", "world.object", "one of"),
        ("[world.human]\nmax_speed_m_s = 0.2", "world.human.max_speed_m_s", "< 0.1"),
        ("[world]\ncloth_grid = [13]", "world.cloth_grid", "2 elements"),
        ("[world]\nseed = -1", "world.seed", ">= 0"),
        (
            "[world.human]\nmin_separation_m = 0.3\nmax_separation_m = 0.2",
            "world.human.min_separation_m",
            "<",
        ),
        ("robot = 'y u m i'", "robot", "letters"),
        ("[world]\nphysics_rate_hz = nan", "world.physics_rate_hz", "finite"),
    ],
)
def test_bad_values_name_the_field(text: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        loads(text, source="bad.toml")
    assert info.value.field == field
    assert words in str(info.value)
    assert str(info.value).startswith("bad.toml: ")


def test_missing_keys_take_the_embedded_default() -> None:
    cfg = loads("[world]\nobject = 'cloth'\n[world.camera]\nwidth_px = 320", source="partial.toml")
    assert cfg.world.object == "cloth"
    assert cfg.world.human.enabled is False  # from the embedded default, not HumanConfig()
    assert cfg.world.camera.width_px == 320 and cfg.world.camera.height_px == 480
    assert cfg.perception.features == ("centroid", "distance(0,1)")


def test_invalid_toml_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        loads("[world\nobject=", source="broken.toml")


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "nope.toml")


def test_cli_exits_2_with_one_line_for_a_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[world]\nphysics_rate_hz = 500.0\n", encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "rtdom.cli", "demo", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=300,  # only stops a hang: the CLI answers in seconds
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "world.control_rate_hz" in lines[0] and str(bad) in lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize("command", ["run", "config check"])
def test_cli_exits_2_with_one_line_for_a_config_that_is_not_utf8(
    tmp_path: Path, command: str
) -> None:
    """Issue 15, item 7: a Latin-1 file used to end in a UnicodeDecodeError traceback."""
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("# r\xe9glage du robot\n[world]\nobject = 'cloth'\n".encode("latin-1"))
    args = (
        ["config", "check", str(bad)]
        if command == "config check"
        else ["run", "--config", str(bad)]
    )
    proc = subprocess.run(
        [sys.executable, "-m", "rtdom.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,  # only stops a hang: the CLI answers in seconds
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(bad) in lines[0] and "not UTF-8" in lines[0] and "0xe9" in lines[0]


def test_cli_config_check_accepts_shipped_files() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "rtdom.cli", "config", "check", *map(str, SHIPPED)],
        capture_output=True,
        text=True,
        timeout=300,  # only stops a hang: the CLI answers in seconds
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count(": ok") == len(SHIPPED)


def test_config_show_round_trips(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtdom.cli",
            "config",
            "show",
            "--config",
            str(CONFIG_DIR / "towel.toml"),
        ],
        capture_output=True,
        text=True,
        timeout=300,  # only stops a hang: the CLI answers in seconds
    )
    assert proc.returncode == 0, proc.stderr
    again = loads(proc.stdout, source="shown.toml")
    assert again == load(CONFIG_DIR / "towel.toml")
