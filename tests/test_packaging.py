"""pyproject.toml describes the tree it packages: every package found, no data glob for nothing."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _pyproject() -> dict:  # type: ignore[type-arg]
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_every_package_data_glob_matches_a_file() -> None:
    """A glob for a folder that does not exist ships nothing and misleads the reader."""
    data = _pyproject().get("tool", {}).get("setuptools", {}).get("package-data", {})
    for package, globs in data.items():
        folder = ROOT.joinpath(*package.split("."))
        for pattern in globs:
            assert any(folder.glob(pattern)), f"package-data {package}: {pattern!r} matches nothing"


def test_every_source_folder_is_a_package_the_find_includes() -> None:
    include = _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]
    assert include == ["rtdom*"]
    for folder in (ROOT / "rtdom").rglob("*"):
        if folder.is_dir() and any(folder.glob("*.py")):
            assert (folder / "__init__.py").is_file(), f"{folder.relative_to(ROOT)}: no __init__.py"
