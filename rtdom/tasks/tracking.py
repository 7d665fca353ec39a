"""How closely the forest in the daemon's loop keeps the cloth task while the human moves.

:func:`track_expert` runs the daemon's control loop in lockstep with the simulated world
(:func:`rtdom.runtime.lockstep.make_lockstep`: the configured controller built from its model
file, the image features rendered from the world, the envelope, leash, IK and the Ruckig
servo as in the daemon), starts the goal-free policy as ``rtdom cmd start`` does (or not:
the robot then holds still, the baseline), and measures each tick the distance
``‖r_TCP − r*‖`` (6-D, [m]) between the measured TCPs and the expert's configuration for the
human's hands, in the robot base frame. The same seed gives the same human motion with and
without the policy, so the two runs compare like for like.

This is the closed-loop figure of the issue's "the closed loop keeps the cloth's shape while
the human moves"; ``tools/forest_tracking.py`` prints it for a trained model. Unlike
``rtdom eval forest`` (one action per 0.33 s DAgger sample, executed directly), it measures
what the robot does under the daemon's 30 Hz loop, gain and motion limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtdom.config import Config
from rtdom.runtime.lockstep import make_lockstep
from rtdom.runtime.modes import HoldReason
from rtdom.tasks.cloth_tasks import ClothTask, expert_action, get_task

__all__ = ["Tracking", "track_expert"]


@dataclass
class Tracking:
    """Per-tick results of :func:`track_expert`."""

    errors_m: np.ndarray  #: (ticks,) ‖r_TCP − r*‖ [m]
    r_star_m: np.ndarray  #: (ticks, 6) the expert's configuration, base frame [m]
    unheld_ticks: int  #: ticks the loop ran the controller (no hold reason)
    act_errors: int  #: controller exceptions the loop caught
    ik_failures: int  #: ticks whose IK failed


def track_expert(
    cfg: Config, task: ClothTask | str, ticks: int, seed: int, *, start: bool = True
) -> Tracking:
    """Run ``ticks`` control ticks on world seed ``seed`` (module docstring); ``start``
    false leaves the policy unstarted (the robot holds its pose)."""
    if ticks < 1:
        raise ValueError(f"ticks: must be >= 1 (got {ticks})")
    t = get_task(task) if isinstance(task, str) else task
    errors = np.empty(ticks)
    stars = np.empty((ticks, 6))
    unheld = 0
    with make_lockstep(cfg, seed=seed) as run:
        if run.world.human_positions() is None:
            raise ValueError("cfg: the cloth tasks need world.human.enabled")
        run.step()
        if start:
            run.loop.start_command()
        for k in range(ticks):
            run.step()
            hp = run.world.human_positions()
            assert hp is not None  # checked before the first tick
            hands = run.world.to_base(hp)
            stars[k] = expert_action(t, hands[0], hands[1])
            errors[k] = float(np.linalg.norm(run.world.tcp_positions_base() - stars[k]))
            unheld += int(run.loop.out.hold is HoldReason.NONE)
        return Tracking(
            errors_m=errors,
            r_star_m=stars,
            unheld_ticks=unheld,
            act_errors=run.loop.act_errors,
            ik_failures=run.loop.ik_failures,
        )
