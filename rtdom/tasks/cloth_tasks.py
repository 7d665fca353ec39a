"""The paper's three cloth tasks and their experts (paper, "Random forest-based DOM controller").

The robot holds corners v0 (left gripper) and v1 (right gripper) of the 35 cm × 30 cm cloth,
the scripted human holds v2 (adjacent to v0) and v3 (adjacent to v1). The control action is
the 6-D configuration ``r = [v0; v1]`` of the two gripper TCPs. Given the human's hands, the
expert (which, unlike the robot, knows where the hands are) asks for

    straight:  v0 = v2 + 0.35 n,    v1 = v3 + 0.35 n
    bent:      v0 = v2 + 0.175 n,   v1 = v3 + 0.175 n
    twisted:   v0 = v3 + 0.175 n,   v1 = v2 + 0.175 n

with ``n`` the horizontal unit vector orthogonal to the hands' line.

Sign of ``n``. The paper writes ``n = z × (v3 − v2) / ‖z × (v3 − v2)‖``. With the paper's own
corner layout (v0 = (0, 0, 0), v1 = (0.3, 0, 0), v2 = (0, 0.35, 0), v3 = (0.3, 0.35, 0), z up)
that vector is +y, which would put v0 at (0, 0.7, 0): the cloth folded over beyond the human,
not "straight". The orientation that reproduces the layout (straight at rest gives back the
rest corners exactly) is the opposite one, ``n = (v3 − v2) × z / ‖·‖``, pointing from the human
toward the robot; this module uses it, so the straight expert at rest is the flat cloth (the
paper's ``z`` is presumably the camera's axis, pointing down). The same holds in the world
of :mod:`rtdom.hal.scene`: hands at (0.75, ±0.15, 0.2) m give v0 = (0.40, 0.15, 0.2) m, the
left gripper's rest TCP.

Frames and units: positions in any right-handed frame whose ``z`` is up (the world frame,
or the robot base frame: :func:`expert_action` commutes with translations and with rotations
about z) [m]. Pure math, no allocation concerns: it runs once per DAgger sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CLOTH_LENGTH_M",
    "CLOTH_WIDTH_M",
    "TASKS",
    "ClothTask",
    "expert_action",
    "get_task",
    "hand_normal",
    "task_names",
]

#: The cloth's side from the robot's corners to the human's (v0 → v2) [m] (paper: 35 cm).
CLOTH_LENGTH_M = 0.35
#: The cloth's side between the robot's corners (v0 → v1) [m] (paper: 30 cm).
CLOTH_WIDTH_M = 0.30
#: Hands closer than this have no defined normal (the human keeps ≥ 0.05 m) [m].
_MIN_HAND_SEPARATION_M = 1e-6
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ClothTask:
    """One of the paper's tasks: the expert's offset ``distance_m`` along the hands' normal
    and whether the robot's corners go to the *opposite* hands (``swap``, twisted)."""

    name: str
    distance_m: float
    swap: bool
    description: str


#: The registry: the paper's three tasks, by name.
TASKS: dict[str, ClothTask] = {
    t.name: t
    for t in (
        ClothTask("straight", CLOTH_LENGTH_M, False, "keep the cloth straight (flat, taut)"),
        ClothTask("bent", 0.5 * CLOTH_LENGTH_M, False, "keep the cloth bent (sagging halfway)"),
        ClothTask(
            "twisted", 0.5 * CLOTH_LENGTH_M, True, "keep the cloth twisted (corners swapped)"
        ),
    )
}


def task_names() -> tuple[str, ...]:
    """The registered task names, in the paper's order."""
    return tuple(TASKS)


def get_task(name: str) -> ClothTask:
    """The task called ``name``; ValueError listing the valid names if there is none."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"task: unknown task {name!r} (valid tasks: {', '.join(task_names())})"
        ) from None


def _hand(name: str, p: object) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be 3 finite numbers [m] (got {p!r})")
    return a


def hand_normal(v2_m: np.ndarray, v3_m: np.ndarray) -> np.ndarray:
    """Unit vector ``(v3 − v2) × z / ‖·‖``: horizontal, orthogonal to the hands' line, from the
    human toward the robot (see the module docstring for the sign). Raises ValueError when
    the hands coincide in the horizontal plane (no normal)."""
    v2 = _hand("v2_m", v2_m)
    v3 = _hand("v3_m", v3_m)
    c = np.cross(v3 - v2, _Z)
    norm = float(np.linalg.norm(c))
    if not norm > _MIN_HAND_SEPARATION_M:
        raise ValueError(
            f"v2_m, v3_m: hands are vertically aligned or coincide ({v2}, {v3}); no normal"
        )
    return c / norm


def expert_action(task: ClothTask | str, v2_m: np.ndarray, v3_m: np.ndarray) -> np.ndarray:
    """The expert's action ``r* = [v0; v1]`` (6,) [m] for hands ``v2_m``, ``v3_m`` (3,) [m].

    Same frame as the inputs (z up). ``task`` is a :class:`ClothTask` or a registered name.
    """
    t = get_task(task) if isinstance(task, str) else task
    v2 = _hand("v2_m", v2_m)
    v3 = _hand("v3_m", v3_m)
    n = hand_normal(v2, v3)
    a, b = (v3, v2) if t.swap else (v2, v3)
    out = np.empty(6)
    out[:3] = a + t.distance_m * n
    out[3:] = b + t.distance_m * n
    return out
