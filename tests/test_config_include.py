"""Config includes: a generated fragment (the camera calibration) merged into a config."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtdom.config import ConfigError, load, loads

FRAGMENT = """
[camera]
position_base_m = [0.98, 0.0, 0.8]
quat_base_wxyz = [0.2, -0.678, -0.678, 0.2]

[camera.calibration]
views = 12
views_q_rad = [[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]]
"""


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def test_an_included_fragment_sets_the_camera_pose(tmp_path: Path) -> None:
    _write(tmp_path, "cal.toml", FRAGMENT)
    main = _write(tmp_path, "robot.toml", 'include = ["cal.toml"]\n[camera]\nfps = 15\n')
    cfg = load(main)
    assert cfg.camera.position_base_m == (0.98, 0.0, 0.8)
    assert cfg.camera.fps == 15  # the including file's own keys in the same table stay
    assert cfg.camera.calibration.views == 12
    assert cfg.camera.calibration.views_q_rad == ((0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7),)


def test_include_paths_are_relative_to_the_including_file(tmp_path: Path) -> None:
    sub = tmp_path / "cell"
    sub.mkdir()
    _write(sub, "cal.toml", FRAGMENT)
    main = _write(sub, "robot.toml", 'include = ["cal.toml"]\n')
    assert load(main).camera.calibration.views == 12
    assert loads('include = ["cal.toml"]\n', base_dir=sub).camera.calibration.views == 12


def test_a_key_set_twice_is_an_error_naming_both_files(tmp_path: Path) -> None:
    frag = _write(tmp_path, "cal.toml", FRAGMENT)
    main = _write(
        tmp_path, "robot.toml", 'include = ["cal.toml"]\n[camera]\nposition_base_m = [1, 0, 0]\n'
    )
    with pytest.raises(ConfigError) as exc:
        load(main)
    assert exc.value.source == str(frag)
    assert exc.value.field == "camera.position_base_m"
    assert str(main) in exc.value.message


@pytest.mark.parametrize(
    ("fragment", "field", "words"),
    [
        ('include = ["other.toml"]\n', "include", "may not include"),
        ("[camera]\nfps = 7\n", "camera.fps", "must be one of"),
        ("[camera.calibration]\nbogus = 1\n", "camera.calibration.bogus", "unknown key"),
    ],
)
def test_a_bad_fragment_is_refused_naming_the_fragment(
    tmp_path: Path, fragment: str, field: str, words: str
) -> None:
    frag = _write(tmp_path, "cal.toml", fragment)
    main = _write(tmp_path, "robot.toml", 'include = ["cal.toml"]\n')
    with pytest.raises(ConfigError) as exc:
        load(main)
    assert exc.value.source == str(frag) and exc.value.field == field
    assert words in exc.value.message


def test_a_missing_fragment_or_a_bad_include_value_is_refused(tmp_path: Path) -> None:
    main = _write(tmp_path, "robot.toml", 'include = ["nowhere.toml"]\n')
    with pytest.raises(ConfigError, match="cannot read"):
        load(main)
    with pytest.raises(ConfigError, match="include: must be an array of file names"):
        loads('include = "cal.toml"\n')
