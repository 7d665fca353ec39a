"""Controllers are pure computation: importing rtdom.control pulls in no HAL or transport."""

from __future__ import annotations

import subprocess
import sys

MODULES = [
    "rtdom.control.base",
    "rtdom.control.config",
    "rtdom.control.dictionary",
    "rtdom.control.fogpr",
    "rtdom.control.forest",
    "rtdom.control.jacobian",
    "rtdom.control.linear",
    "rtdom.control.modelfile",
    "rtdom.control.registry",
    "rtdom.control.standard_gpr",
    "rtdom.control.synthetic",
]


def test_no_hal_or_transport_import() -> None:
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in MODULES)
        + "bad = sorted(m for m in sys.modules if m.startswith(('rtdom.hal', 'rtdom.transport')))\n"
        + "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""
