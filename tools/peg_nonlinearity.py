"""How far from linear the peg-in-hole hole centres' response is over the task's own goal motions.

Per fabric variant and per seed (the seed's peg placement, :func:`rtdom.tasks.peg_in_hole.peg_offset`,
its yaw times ``yaw_scale``): on the variant's world with the pegs moved 2 m away (the fabric's
own response, no contact), settle 3 s at home, then

- ``J0``: the finite-difference Jacobian ∂s/∂r of the hole centres s (6-D) with respect to the
  two TCP positions r (6-D), central differences of ``--step-mm`` (each move a 0.5 s ramp and
  1 s still, IK with the orientation held, as the loop does);
- the *rigid goal motion*: the grippers moved as a rigid pair by the horizontal rotation and
  translation that takes the home hole centres onto the peg axes, and each lowered by its hole's
  height above the lowered target (the goal's 8–9 cm), ramped 1.5 s and held 1.5 s; ``s_g`` the
  hole centres there and ``Jg`` the Jacobian there.

Printed per variant (median and largest over the seeds):

- ``lin_err``: ‖Δs − J0·Δr‖ / ‖Δs‖, how wrong the best local linear map at the start
  predicts the goal motion's response (0: linear);
- ``dJ``: ‖Jg − J0‖_F / ‖J0‖_F, how much the interaction matrix changes between start and goal;
- ``miss``: the largest horizontal distance [mm] of a hole centre from its peg axis after the
  rigid goal motion (what a controller must correct beyond "the holes follow the grippers");
- ``reach``: the largest distance [mm] of a TCP from where the rigid goal motion commanded it
  (IK at a joint limit, or the fabric holding the arm back);
- ``eig``: the smallest real part of the eigenvalues of J0 and Jg: the linear servo's fixed
  ``G = −I`` (and the Jacobian's start ``Ĵ = I``) converge locally only while it is > 0.

A variant is ``name=material/hole_row/yaw_scale``: material ``unstretchable``,
``stretchable`` or ``E:T`` (a shell of Young's modulus E [Pa] and stiffness thickness T [m]),
hole_row the grid row (0–7) of the holes' cells (the task's 5; 7 is the far edge's cell),
yaw_scale the factor on the seed's peg yaw (the task's ±15°). The hole row is set by
replacing the fabric's builder in this process (the tool's own, nothing shipped reads it)::

    .venv/bin/python tools/peg_nonlinearity.py --variants d=unstretchable/5/1,far=unstretchable/7/1 --seeds 4 --seed 500
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

#: The task's worlds and candidates (name → material/hole_row/yaw_scale).
DEFAULT_VARIANTS = (
    "d=unstretchable/5/1,e=stretchable/5/1,far=unstretchable/7/1,yaw2=unstretchable/5/2,"
    "drape=1e8:0.001/5/1,drape_far=1e8:0.001/7/1,drape_far_yaw2=1e8:0.001/7/2"
)


def _parse_variant(text: str) -> tuple[str, str, int, float]:
    name, _, rest = text.partition("=")
    parts = rest.split("/")
    if not name or len(parts) != 3:
        raise ValueError(f"variant {text!r}: expected name=material/hole_row/yaw_scale")
    material = parts[0]
    try:
        if ":" in material:
            young, thick = (float(v) for v in material.split(":"))
            if not (young > 0 and thick > 0):
                raise ValueError
        elif material not in ("unstretchable", "stretchable"):
            raise ValueError
        row, _ = int(parts[1]), float(parts[2])
    except ValueError:
        raise ValueError(
            f"variant {text!r}: material is unstretchable, stretchable or E:T (> 0), "
            "hole_row an integer, yaw_scale a number"
        ) from None
    if not 0 <= row <= 7:
        raise ValueError(f"variant {text!r}: hole_row must be 0..7 (got {row})")
    return name, parts[0], row, float(parts[2])


def _use_variant(material: str, row: int) -> str:
    """Make this process's fabric the variant's; returns the ``fabric_material`` to use."""
    import rtdom.hal.scene as scene
    import rtdom.world.objects as objects

    if not hasattr(objects, "_rtdom_fabric_orig"):
        objects._rtdom_fabric_orig = objects._fabric  # type: ignore[attr-defined]
    orig = objects._rtdom_fabric_orig  # type: ignore[attr-defined]

    def fabric() -> Any:
        spec = orig()
        if row == 5:
            return spec
        return _fabric_with_holes(spec, ((3, row), (8, row)))

    objects._fabric = fabric
    if not hasattr(scene, "_rtdom_materials_orig"):
        scene._rtdom_materials_orig = dict(scene.FABRIC_MATERIALS)  # type: ignore[attr-defined]
    scene.FABRIC_MATERIALS.update(scene._rtdom_materials_orig)  # type: ignore[attr-defined]
    if ":" in material:
        # The config takes only the shipped names: the shell goes in under "unstretchable".
        young, thick = (float(v) for v in material.split(":"))
        scene.FABRIC_MATERIALS["unstretchable"] = scene.FabricMaterial(young, 0.3, thick, 0.002)
        return "unstretchable"
    return material


def _fabric_with_holes(spec: Any, holes: tuple[tuple[int, int], ...]) -> Any:
    import dataclasses

    from rtdom.world.objects import PegSpec, _grid_triangles, _markers, grid_index

    nx, ny = spec.grid
    dx, dy = spec.size_m[0] / (nx - 1), spec.size_m[1] / (ny - 1)
    (ax, ay), (bx, by) = holes
    markers = _markers(
        tuple(m.name for m in spec.markers),
        (
            grid_index(ax, ay, nx),
            grid_index(ax + 1, ay + 1, nx),
            grid_index(bx, by, nx),
            grid_index(bx + 1, by + 1, nx),
        ),
    )
    pegs = tuple(
        PegSpec(p.name, ((hx + 0.5) * dx, (hy + 0.5) * dy), p.radius_m, p.height_m)
        for p, (hx, hy) in zip(spec.pegs, holes, strict=True)
    )
    return dataclasses.replace(
        spec,
        elements=_grid_triangles(nx, ny, holes),
        markers=markers,
        holes=holes,
        pegs=pegs,
    )


def _jacobian(run: Any, step_m: float) -> np.ndarray:
    from rtdom.tasks.shapes import move_by_offsets

    J = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = step_m
        plus = move_by_offsets(run, e.reshape(2, 3), ramp_ticks=15, settle_ticks=30)
        minus = move_by_offsets(run, -2 * e.reshape(2, 3), ramp_ticks=15, settle_ticks=30)
        move_by_offsets(run, e.reshape(2, 3), ramp_ticks=15, settle_ticks=30)
        J[:, k] = (plus - minus) / (2 * step_m)
    return J


def _rigid_offsets(s0: np.ndarray, target: np.ndarray, home: np.ndarray) -> np.ndarray:
    """Gripper offsets (2, 3): the horizontal rigid motion taking the home hole centres onto
    the target's, each gripper lowered by its hole's height change."""
    h0, h1 = s0.reshape(2, 3), target.reshape(2, 3)
    v0, v1 = h0[1, :2] - h0[0, :2], h1[1, :2] - h1[0, :2]
    a = np.arctan2(v1[1], v1[0]) - np.arctan2(v0[1], v0[0])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c0, c1 = h0[:, :2].mean(0), h1[:, :2].mean(0)
    xy = (home[:, :2] - c0) @ R.T + c1
    z = home[:, 2] + (h1[:, 2] - h0[:, 2])
    return np.column_stack([xy, z]) - home


def measure(variant: str, seed: int, *, step_mm: float = 10.0) -> dict[str, Any]:
    """The figures of one variant on one seed's placement (module docstring)."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks import peg_in_hole
    from rtdom.tasks.shapes import gripper_positions, move_by_offsets
    from rtdom.tasks.study import study_config

    name, material, row, yaw_scale = _parse_variant(variant)
    mat = _use_variant(material, row)
    dx, dy, yaw = peg_in_hole.peg_offset(seed)
    world = {"fabric_material": mat, "peg_offset": [dx, dy, yaw * yaw_scale]}
    cfg = study_config("fabric_unstretchable", {"world": world})
    target = peg_in_hole.goal_targets(cfg)[1]
    away = study_config("fabric_unstretchable", {"world": {**world, "peg_offset": [2.0, 0.0, 0.0]}})
    with make_lockstep(away) as run:
        for _ in range(90):
            run.world.step()
        home = gripper_positions(run)
        s0 = move_by_offsets(run, np.zeros((2, 3)), ramp_ticks=15, settle_ticks=30)
        J0 = _jacobian(run, 1e-3 * step_mm)
        dr = _rigid_offsets(s0, target, home)
        sg = move_by_offsets(run, dr, ramp_ticks=45, settle_ticks=45)
        reach = np.linalg.norm(gripper_positions(run) - (home + dr), axis=1).max()
        Jg = _jacobian(run, 1e-3 * step_mm)
        finite = bool(run.world.is_finite())
        sag = float(np.mean(home[:, 2] - s0.reshape(2, 3)[:, 2]))
    ds = sg - s0
    pred = J0 @ dr.reshape(-1)
    miss = np.linalg.norm((sg - target).reshape(2, 3)[:, :2], axis=1)
    return {
        "variant": name,
        "spec": variant.partition("=")[2],
        "seed": seed,
        "peg_offset": world["peg_offset"],
        "hole_sag_mm": 1000 * sag,
        "lin_err": float(np.linalg.norm(ds - pred) / np.linalg.norm(ds)),
        "dJ": float(np.linalg.norm(Jg - J0) / np.linalg.norm(J0)),
        "miss_mm": 1000 * float(miss.max()),
        "reach_mm": 1000 * float(reach),
        "eig0": float(np.linalg.eigvals(J0).real.min()),
        "eigg": float(np.linalg.eigvals(Jg).real.min()),
        "finite": finite,
        "J0": J0.round(4).tolist(),
        "Jg": Jg.round(4).tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--variants", default=DEFAULT_VARIANTS, help="name=material/row/yaw_scale,…")
    p.add_argument("--seeds", type=int, default=4, help="placements per variant")
    p.add_argument("--seed", type=int, default=500, help="first seed (tuning seeds: 500-509)")
    p.add_argument("--step-mm", type=float, default=10.0, help="finite-difference step [mm]")
    p.add_argument("--json", default=None, help="write every row here")
    a = p.parse_args(argv)
    try:
        variants = [v for v in a.variants.split(",") if v]
        for v in variants:
            _parse_variant(v)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.seeds < 1 or a.step_mm <= 0:
        print("error: --seeds must be >= 1 and --step-mm > 0", file=sys.stderr)
        return 2
    rows = []
    print(
        f"{'variant':16} {'spec':22} {'sag mm':>7} {'lin_err p50/max':>16} {'dJ p50/max':>13} "
        f"{'miss mm p50/max':>16} {'reach mm':>8} {'eig min J0/Jg':>14} finite"
    )
    for v in variants:
        rs = [measure(v, s, step_mm=a.step_mm) for s in range(a.seed, a.seed + a.seeds)]
        rows += rs

        def col(k: str, rs: list[dict[str, Any]] = rs) -> np.ndarray:
            return np.array([r[k] for r in rs])

        print(
            f"{rs[0]['variant']:16} {rs[0]['spec']:22} {np.median(col('hole_sag_mm')):7.1f} "
            f"{np.median(col('lin_err')):7.3f}/{col('lin_err').max():.3f} "
            f"{np.median(col('dJ')):6.3f}/{col('dJ').max():.3f} "
            f"{np.median(col('miss_mm')):7.1f}/{col('miss_mm').max():.1f} "
            f"{col('reach_mm').max():8.1f} "
            f"{col('eig0').min():6.3f}/{col('eigg').min():.3f}  {all(col('finite'))}",
            flush=True,
        )
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"step_mm": a.step_mm, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
