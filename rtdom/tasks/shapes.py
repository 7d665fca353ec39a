"""Goal shapes for the feature-servo tasks: the features the object shows after a known move.

A user of the real robot teaches a goal by showing it; in simulation rtdom makes one the same
way: from the home pose, the grippers move open loop (IK, orientation held) by fixed offsets,
the object settles, and the features of that state are the goal. The closed loop then starts
again from home and has to find its own way there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from rtdom.config import Config

if TYPE_CHECKING:
    from rtdom.runtime.lockstep import LockstepRun

#: Default gripper offsets from home, base frame [m]: lift and push the left gripper, push
#: the right one. The grippers' separation grows by about 1 cm, well inside the safety
#: envelope's band (0.30 m held, 0.34 m at most), so the goal does not sit on a limit.
DEFAULT_OFFSETS_M = np.array([[0.06, 0.005, 0.05], [0.03, -0.005, 0.0]])


def goal_from_offsets(
    cfg: Config,
    offsets_m: np.ndarray = DEFAULT_OFFSETS_M,
    *,
    ramp_ticks: int = 45,
    settle_ticks: int = 45,
    tracked: bool = False,
) -> np.ndarray:
    """Feature vector of the object after moving the grippers by ``offsets_m`` (2, 3) [m].

    Runs in lockstep on a fresh world (seeded from ``cfg.world.seed``). ``tracked``: take
    the features from the rendered camera frame (marker tracking) instead of ground truth,
    so the goal is in the same terms as the perception process's output.
    """
    from rtdom.runtime.lockstep import make_lockstep

    with make_lockstep(cfg, tracked=tracked) as run:
        return move_by_offsets(run, offsets_m, ramp_ticks=ramp_ticks, settle_ticks=settle_ticks)


def gripper_positions(run: LockstepRun) -> np.ndarray:
    """The two TCP positions of lockstep ``run``'s robot now, by FK of the measured joints
    (2, 3) [m], left then right: where :meth:`GoalRange.offsets` moves them from."""
    kin, world = run.loop.kin, run.world
    return np.stack([kin.fk(a, world.joint_state(a)[0])[:3, 3] for a in ("left", "right")])


def move_by_offsets(
    run: LockstepRun, offsets_m: np.ndarray, *, ramp_ticks: int = 45, settle_ticks: int = 45
) -> np.ndarray:
    """Move the grippers of lockstep ``run`` open loop by ``offsets_m`` (2, 3) [m] from where
    they are (IK, orientation held; a linear ramp over ``ramp_ticks``, then ``settle_ticks``
    still), and return the features of the settled state (ValueError for bad offsets,
    RuntimeError when the features are invalid there). The loop's controller is not ticked.
    """
    offsets = np.asarray(offsets_m, dtype=float)
    if offsets.shape != (2, 3) or not np.all(np.isfinite(offsets)):
        raise ValueError(
            f"offsets_m: expected finite (2, 3) offsets [m], got shape {offsets.shape}"
        )
    world, kin = run.world, run.loop.kin
    start = {arm: kin.fk(arm, world.joint_state(arm)[0]) for arm in ("left", "right")}
    for k in range(ramp_ticks + settle_ticks):
        a = min(1.0, (k + 1) / ramp_ticks)
        for i, arm in enumerate(("left", "right")):
            T = start[arm]
            r = kin.ik(
                arm, T[:3, 3] + a * offsets[i], world.joint_state(arm)[0], R_target=T[:3, :3]
            )
            world.set_joint_targets(arm, r.q_rad)
        world.step()
    sample = run.features.capture()
    if not sample.valid:
        raise RuntimeError(f"goal shape has no valid features: {sample.reason}")
    return sample.values.copy()
