"""Measure a fabric material in the MuJoCo world: sag under gravity, stretch under a pull.

The table in :mod:`rtdom.tasks.peg_in_hole` comes from this tool. Per setting, on the fabric
world (clamped corners, 480 Hz): settle ``--settle-s`` at home, then both grippers commanded
outward by half of ``--pull-mm`` each (1 s ramp) and held 1 s. Printed and written
(``--json``): the hole centres' and the far edge's sag below the grippers [mm], the hole
centres' distance at rest and pulled [mm], the separation the grippers reached [mm], the
largest edge strain, the largest grasp error [mm], and whether every number stayed finite.

A setting is ``limp`` (the scene's inextensible, bendless fabric), ``unstretchable`` or
``stretchable`` (the shipped materials), or ``E:T`` for a shell of Young's modulus E [Pa] and
stiffness thickness T [m] (``elastic2d="both"``)::

    .venv/bin/python tools/fabric_materials.py --materials limp,unstretchable,stretchable,1e9:0.0005
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np


def measure(material: str, *, settle_s: float = 3.0, pull_mm: float = 20.0) -> dict[str, Any]:
    """The figures of one setting (module docstring)."""
    import rtdom.hal.scene as scene
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.study import study_config
    from rtdom.world.objects import grid_index

    name = material
    if ":" in material:
        young, thick = (float(v) for v in material.split(":"))
        scene.FABRIC_MATERIALS["custom"] = scene.FabricMaterial(young, 0.3, thick, 0.002)
        name = "custom"
    cfg = study_config("fabric", {"world": {"fabric_material": name}})
    settle_ticks = round(settle_s * cfg.world.control_rate_hz)
    with make_lockstep(cfg) as run:
        w, kin = run.world, run.loop.kin
        obj = w.layout.object
        nx, ny = obj.grid
        T0 = {a: kin.fk(a, w.joint_state(a)[0]) for a in ("left", "right")}
        edges = {
            (min(a, b), max(a, b))
            for t in obj.elements
            for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
        }
        E = np.array(sorted(edges))
        rest_len = np.linalg.norm(obj.points_m[E[:, 0]] - obj.points_m[E[:, 1]], axis=1)

        def holes() -> np.ndarray:
            v = w.vertex_positions()
            return np.array(
                [
                    v[[grid_index(hx + i, hy + j, nx) for i in (0, 1) for j in (0, 1)]].mean(0)
                    for hx, hy in obj.holes
                ]
            )

        def strain() -> float:
            v = w.vertex_positions()
            return float(np.max(np.linalg.norm(v[E[:, 0]] - v[E[:, 1]], axis=1) / rest_len - 1))

        for _ in range(settle_ticks):
            w.step()
        h = holes()
        z_grip = T0["left"][2, 3]
        far = w.vertex_positions()[grid_index(nx // 2, ny - 1, nx)]
        out: dict[str, Any] = {
            "material": material,
            "hole_sag_mm": 1000 * float(np.mean(z_grip - h[:, 2])),
            "far_edge_sag_mm": 1000 * float(z_grip - far[2]),
            "hole_distance_rest_mm": 1000 * float(np.linalg.norm(h[0] - h[1])),
            "edge_strain_rest": strain(),
        }
        axis = T0["left"][:3, 3] - T0["right"][:3, 3]
        axis /= np.linalg.norm(axis)
        ramp = round(cfg.world.control_rate_hz)
        for k in range(2 * ramp):
            a = min(1.0, (k + 1) / ramp)
            for arm, sign in (("left", 1.0), ("right", -1.0)):
                T = T0[arm]
                target = T[:3, 3] + sign * a * 0.0005 * pull_mm * axis
                r = kin.ik(arm, target, w.joint_state(arm)[0], R_target=T[:3, :3])
                w.set_joint_targets(arm, r.q_rad)
            w.step()
        h = holes()
        tcp = w.tcp_positions_base().reshape(2, 3)
        out.update(
            separation_commanded_mm=1000
            * float(np.linalg.norm(T0["left"][:3, 3] - T0["right"][:3, 3]))
            + pull_mm,
            separation_reached_mm=1000 * float(np.linalg.norm(tcp[0] - tcp[1])),
            hole_distance_pulled_mm=1000 * float(np.linalg.norm(h[0] - h[1])),
            edge_strain_pulled=strain(),
            grasp_error_mm=1000 * w.max_grasp_error_m(),
            finite=bool(w.is_finite()),
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--materials", default="limp,unstretchable,stretchable")
    p.add_argument("--settle-s", type=float, default=3.0, help="settling time at home [s]")
    p.add_argument("--pull-mm", type=float, default=20.0, help="separation increase [mm]")
    p.add_argument("--json", default=None, help="write the figures here")
    a = p.parse_args(argv)
    rows = [
        measure(m, settle_s=a.settle_s, pull_mm=a.pull_mm)
        for m in filter(None, a.materials.split(","))
    ]
    cols = (
        "hole_sag_mm",
        "far_edge_sag_mm",
        "hole_distance_rest_mm",
        "separation_reached_mm",
        "hole_distance_pulled_mm",
        "edge_strain_pulled",
    )
    print(f"{'material':16} " + " ".join(f"{c:>24}" for c in cols) + "  finite")
    for r in rows:
        print(f"{r['material']:16} " + " ".join(f"{r[c]:24.3f}" for c in cols) + f"  {r['finite']}")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"settle_s": a.settle_s, "pull_mm": a.pull_mm, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
