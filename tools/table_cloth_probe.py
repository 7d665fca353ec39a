"""Measure the cloth lying on the table: what the paper's benchmarks 4-6 need of the world.

Issue 17 asks for flattening, placement and folding of a cloth on the table, and, where grasp
changes or table contact make a task impossible, what was tried and measured. This tool builds
the 13×15 cloth of ``configs/cloth.toml`` with ``[world] object_start = "table"`` (flat on the
table, near corners v0, v1 in the grippers 5 mm above the table top, no human) and prints:

1. rest: after the reset's settling, the largest vertex speed per 0.5 s of holding still,
   the deepest penetration of a vertex's sphere into the table top, the lowest and highest
   vertex; CPU time per 30 Hz control period (16 physics steps) of this world against the
   in-air four-corner cloth (study object ``cloth``) and against the table world with flex
   self-collision (``selfcollide="auto"``) switched on;
2. reach: at which x and z the project's IK (cold, from the table home, orientation held)
   converges at y = ±0.15 m, and the default safety envelope's z floor;
3. grasp switching (``MjData.eq_active``, MuJoCo >= 3): release both grasps, lift the
   grippers 5 cm and grasp again, at the corner (TCP lowered back onto it) and 5 cm above it;
   per case the corner's jump in the first control period, its peak speed and the peak
   constraint and table contact forces;
4. a scripted fold (both grippers lift the near edge 8 cm, carry it over to x = 0.50 m and
   lower it to 1 cm in 4 s, then hold 2 s), with and without self-collision: how much of the
   cloth ends up folded (vertices above 1 cm), the lowest vertex and whether it stays finite;
5. flattening by the held corners: the fold of 4 carried back to the table home (lift,
   carry back, lower; 4 s, hold 2 s): the RMS vertex distance to the flat start as it is and
   after the best planar rigid fit (:func:`rtdom.tasks.table_tasks.planar_fit_rms`), and the
   highest vertex.

    .venv/bin/python tools/table_cloth_probe.py
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

ARMS = ("left", "right")
#: Where the scripted fold lays the near edge [m]: the arms' reach at table height (section 2).
FOLD_X_M = 0.50


def make_world(selfcollide: bool = True, obj: str = "table", cg: bool = False) -> Any:
    """The table world (or ``obj = "cloth"``: the in-air four-corner cloth); without
    ``selfcollide`` the same MJCF with the flex's self-collision off, with ``cg`` solved by
    CG instead of the table world's Newton."""
    import mujoco

    from rtdom.hal.world import World
    from rtdom.tasks.study import study_config

    over = {"world": {"object_start": "table"}} if obj == "table" else {}
    cfg = study_config("cloth", over)
    w = World(cfg.world)
    if obj == "table" and (not selfcollide or cg):
        w.model = mujoco.MjModel.from_xml_string(w.xml)
        if not selfcollide:
            w.model.flex_selfcollide[:] = mujoco.mjtFlexSelf.mjFLEXSELF_NONE
        if cg:
            w.model.opt.solver = mujoco.mjtSolver.mjSOL_CG
        w.data = mujoco.MjData(w.model)
        w.reset(cfg.world.seed)
    return w, cfg


def cpu_per_period_ms(w: Any, periods: int = 90) -> float:
    t0 = time.process_time()
    for _ in range(periods):
        w.step()
    return (time.process_time() - t0) / periods * 1e3


def rest(w: Any, label: str) -> None:
    r = w.layout.object.radius_m
    dt = w.cfg.control_period_s
    print(f"1. rest, {label} (after the reset's 0.5 s settle, grippers holding still)")
    for half in range(4):
        vmax = 0.0
        for _ in range(15):
            a = w.vertex_positions()
            w.step()
            vmax = max(vmax, float(np.linalg.norm(w.vertex_positions() - a, axis=1).max() / dt))
        z = w.vertex_positions()[:, 2]
        print(
            f"   t = {0.5 * (half + 1):.1f} s: max vertex speed {vmax * 1e3:7.3f} mm/s, "
            f"penetration {max(0.0, r - z.min()) * 1e3:.3f} mm, z {z.min() * 1e3:.2f}.."
            f"{z.max() * 1e3:.2f} mm, grasp error {w.max_grasp_error_m() * 1e3:.2f} mm"
        )


def print_reach_grid(kin: Any, home_q: Any, xs: tuple[float, ...], zs: tuple[float, ...]) -> None:
    """Print, per arm (y ±0.15 m) and x in ``xs``, z in ``zs``: whether IK from ``home_q``
    [arm] with the home's tool orientation held converged ('ok' / '--') and the position
    error [mm]. Also used by ``tools/human_task_probe.py``."""
    print("   arm    x [m]  " + "  ".join(f"z={z:5.3f}" for z in zs))
    for arm, y in (("left", 0.15), ("right", -0.15)):
        q0 = np.asarray(home_q[arm])
        R = kin.fk(arm, q0)[:3, :3]
        for x in xs:
            cells = []
            for z in zs:
                res = kin.ik(arm, np.array([x, y, z]), q0, R_target=R)
                e = np.linalg.norm(kin.fk(arm, res.q_rad)[:3, 3] - [x, y, z])
                cells.append(f"{'ok' if res.converged else '--'} {e * 1e3:5.1f}")
            print(f"   {arm:6} {x:5.2f}  " + "  ".join(cells))


def reach() -> None:
    from rtdom.config import Config
    from rtdom.hal.scene import HOME_Q_TABLE_RAD, HOME_TCP_RPY_BASE_RAD
    from rtdom.motion.kinematics import YumiKinematics

    cfg = Config()
    kin = YumiKinematics(cfg.ik)
    zs = (0.005, 0.02, 0.05, 0.10)
    print(
        "2. reach: IK from the table home, tool down (rpy "
        f"{tuple(round(v, 3) for v in HOME_TCP_RPY_BASE_RAD)}), position error [mm], "
        "'ok' = converged"
    )
    print_reach_grid(
        kin, HOME_Q_TABLE_RAD, (0.25, 0.30, 0.40, 0.50, 0.55, 0.60, 0.62, 0.65, 0.70), zs
    )
    env = cfg.envelope
    print(
        f"   default envelope z floor: left {env.left_box_min_m[2]:g} m, right "
        f"{env.right_box_min_m[2]:g} m, x {env.left_box_min_m[0]:g}..{env.left_box_max_m[0]:g} m "
        "(the table tasks lower the floor and move x)"
    )


class Driver:
    """Open-loop gripper motion on a world: per tick IK to a target, orientation held."""

    def __init__(self, w: Any) -> None:
        from rtdom.config import Config
        from rtdom.motion.kinematics import YumiKinematics

        self.w = w
        self.kin = YumiKinematics(Config().ik)
        q = {a: w.joint_state(a)[0] for a in ARMS}
        self.R = {a: self.kin.fk(a, q[a])[:3, :3] for a in ARMS}
        self.p = np.stack([self.kin.fk(a, q[a])[:3, 3] for a in ARMS])

    def move(self, target: np.ndarray, ticks: int, per_tick: Any = None) -> None:
        start = self.p.copy()
        for k in range(ticks):
            self.p = start + (k + 1) / ticks * (np.asarray(target) - start)
            self.hold(1, per_tick)

    def hold(self, ticks: int, per_tick: Any = None) -> None:
        for _ in range(ticks):
            for i, a in enumerate(ARMS):
                r = self.kin.ik(a, self.p[i], self.w.joint_state(a)[0], R_target=self.R[a])
                self.w.set_joint_targets(a, r.q_rad)
            self.w.step()
            if per_tick is not None:
                per_tick()


def forces(w: Any) -> tuple[float, float]:
    """(largest equality-constraint force [N], summed table contact normal force [N])."""
    import mujoco

    m, d = w.model, w.data
    eq = d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    f_eq = float(np.abs(d.efc_force[: d.nefc][eq]).max()) if eq.any() else 0.0
    table = m.geom("table").id
    f = np.zeros(6)
    total = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        if table in (c.geom[0], c.geom[1]) or table in (c.geom1, c.geom2):
            mujoco.mj_contactForce(m, d, i, f)
            total += abs(float(f[0]))
    return f_eq, total


def grasp_switching() -> None:
    w, _ = make_world()
    m, d = w.model, w.data
    eq_ids = [m.equality(f"grasp/{g}").id for g in ("v0", "v1")]
    corner = [w.layout.grasps[i].vertex for i in range(2)]
    drv = Driver(w)
    drv.hold(15)
    print("3. grasp switching with MjData.eq_active (both near corners)")
    c0 = w.vertex_positions()[corner]
    for i in eq_ids:
        d.eq_active[i] = 0
    drv.hold(30)
    c1 = w.vertex_positions()[corner]
    print(
        f"   released, 1 s still: corners moved {np.linalg.norm(c1 - c0, axis=1).max() * 1e3:.2f} mm"
        f" (now z = {c1[:, 2].min() * 1e3:.2f} mm)"
    )
    up = drv.p + [0.0, 0.0, 0.05]
    drv.move(up, 30)
    drv.hold(15)
    c2 = w.vertex_positions()[corner]
    print(
        f"   grippers lifted 5 cm while released: corners moved "
        f"{np.linalg.norm(c2 - c1, axis=1).max() * 1e3:.2f} mm, TCP-corner distance "
        f"{np.linalg.norm(drv.p - c2, axis=1).max() * 1e3:.1f} mm"
    )
    for name in ("5 cm above the corner", "lowered onto the corner"):
        c = w.vertex_positions()[corner]
        p = c + [0.0, 0.0, 0.05 if name.startswith("5 cm") else 0.003]
        drv.move(p, 30)
        drv.hold(15)
        before = w.vertex_positions()[corner]
        tcp = w.tcp_positions_base().reshape(2, 3)
        dist = np.linalg.norm(tcp - before, axis=1).max()
        for i in eq_ids:
            d.eq_active[i] = 1
        peak = {"v": 0.0, "eq": 0.0, "contact": 0.0}
        prev = [before]

        def track(peak: dict[str, float] = peak, prev: list[np.ndarray] = prev) -> None:
            c = w.vertex_positions()[corner]
            peak["v"] = max(peak["v"], float(np.linalg.norm(c - prev[0], axis=1).max() * 30.0))
            prev[0] = c
            f_eq, f_c = forces(w)
            peak["eq"] = max(peak["eq"], f_eq)
            peak["contact"] = max(peak["contact"], f_c)

        drv.hold(1, track)
        jump = np.linalg.norm(w.vertex_positions()[corner] - before, axis=1).max()
        drv.hold(29, track)
        print(
            f"   grasp {name} (TCP-corner {dist * 1e3:.1f} mm): jump in the first period "
            f"{jump * 1e3:.1f} mm, peak corner speed {peak['v']:.2f} m/s, peak constraint force "
            f"{peak['eq']:.2f} N, peak table contact {peak['contact']:.2f} N, grasp error after "
            f"1 s {w.max_grasp_error_m() * 1e3:.2f} mm, finite {w.is_finite()}"
        )
        if name.startswith("5 cm"):
            for i in eq_ids:
                d.eq_active[i] = 0
            drv.hold(30)


def fold(selfcollide: bool) -> None:
    w, _ = make_world(selfcollide)
    drv = Driver(w)
    p0 = drv.p.copy()
    lifted = p0 + [0.0, 0.0, 0.08]
    over = p0.copy()
    over[:, 0] = FOLD_X_M
    over[:, 2] = 0.08
    down = over.copy()
    down[:, 2] = 0.01
    t0 = time.process_time()
    drv.move(lifted, 30)
    drv.move(over, 45)
    drv.move(down, 45)
    drv.hold(60)
    cpu = (time.process_time() - t0) / 180 * 1e3
    v = w.vertex_positions()
    r = w.layout.object.radius_m
    top = v[:, 2] > 0.01
    print(
        f"   self-collision {'on ' if selfcollide else 'off'}: folded (z > 1 cm) {top.sum()} of "
        f"{len(v)} vertices, x {v[:, 0].min():.3f}..{v[:, 0].max():.3f} m, z max "
        f"{v[:, 2].max() * 1e3:.1f} mm, penetration {max(0.0, r - v[:, 2].min()) * 1e3:.2f} mm, "
        f"TCP error {np.linalg.norm(w.tcp_positions_base().reshape(2, 3) - down, axis=1).max() * 1e3:.1f} mm, "
        f"finite {w.is_finite()}, CPU {cpu:.1f} ms per period (with IK)"
    )


def unfold() -> None:
    from rtdom.tasks.table_tasks import planar_fit_rms

    w, _ = make_world()
    flat = w.vertex_positions()
    drv = Driver(w)
    p0 = drv.p.copy()
    over = p0.copy()
    over[:, 0] = FOLD_X_M
    over[:, 2] = 0.08
    down = over.copy()
    down[:, 2] = 0.01
    for target, ticks in ((p0 + [0, 0, 0.08], 30), (over, 45), (down, 45)):
        drv.move(target, ticks)
    drv.hold(30)
    folded = w.vertex_positions()
    for target, ticks in ((over, 30), (p0 + [0, 0, 0.08], 45), (p0, 45)):
        drv.move(target, ticks)
    drv.hold(60)
    v = w.vertex_positions()
    for name, x in (("folded", folded), ("carried back", v)):
        rms = float(np.sqrt(np.mean(np.sum((x - flat) ** 2, axis=1))))
        print(
            f"   {name:12}: RMS to the flat start {rms * 1e3:5.1f} mm, after the planar fit "
            f"{planar_fit_rms(x, flat) * 1e3:5.1f} mm, z max {x[:, 2].max() * 1e3:5.1f} mm"
        )


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)
    w, _ = make_world()
    rest(w, "Newton (the table world's solver)")
    rest(make_world(cg=True)[0], "CG (the in-air worlds' solver)")
    air, _ = make_world(obj="cloth")
    sc, _ = make_world(selfcollide=False)
    print(
        f"   CPU per control period: table {cpu_per_period_ms(w):.2f} ms, in-air four-corner "
        f"cloth {cpu_per_period_ms(air):.2f} ms, table without self-collision "
        f"{cpu_per_period_ms(sc):.2f} ms"
    )
    reach()
    grasp_switching()
    print(f"4. scripted fold: lift 8 cm, carry to x = {FOLD_X_M} m, lower to 1 cm (4 s), hold 2 s")
    fold(True)
    fold(False)
    print("5. the fold carried back to the table home (flattening with the corners held)")
    unfold()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
