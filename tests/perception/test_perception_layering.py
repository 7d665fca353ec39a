"""rtdom.perception is pure computation: it never imports rtdom.hal or rtdom.transport."""

from __future__ import annotations

import ast
from pathlib import Path

import rtdom.perception

FORBIDDEN = ("rtdom.hal", "rtdom.transport", "rtdom.runtime", "rtdom.control")


def test_perception_imports_no_hal_transport_runtime_or_control() -> None:
    root = Path(rtdom.perception.__file__).parent
    files = sorted(root.glob("*.py"))
    assert len(files) >= 8
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                assert not n.startswith(FORBIDDEN), f"{f.name} imports {n}"
