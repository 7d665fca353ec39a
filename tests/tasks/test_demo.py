"""The scripted first demo (``rtdom demo --scripted``) runs headless and writes its outputs."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.cli import main

GRASP_TOL_MM = 2.0


def test_scripted_demo_on_the_cloth(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    cloth = Path(__file__).resolve().parents[2] / "configs" / "cloth.toml"
    rc = main(
        ["demo", "--scripted", "--seconds", "1.5", "--config", str(cloth), "--out", str(tmp_path)]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "Summary" in out and "real-time factor" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["object"] == "cloth"
    assert summary["ticks"] == 45 and summary["ik_not_converged"] == 0
    assert summary["max_grasp_error_mm"] < GRASP_TOL_MM
    assert set(summary["corners_world_m"]) >= {"v0", "v1", "v2", "v3"}
    png = (tmp_path / "final_frame.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
