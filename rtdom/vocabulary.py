"""The words every layer shares: goal modes, daemon modes, event kinds (layer 0).

One enum per concept, imported by everything that speaks of it, so no layer translates
another's copy:

- :class:`GoalMode` — how a goal's targets are used; the goal message
  (:class:`rtdom.transport.messages.GoalRequest`), the goal manager
  (:mod:`rtdom.runtime.goals`) and the visual feedback dictionary's goal set
  (:mod:`rtdom.control.dictionary`).
- :class:`DaemonMode` — what the controller loop is doing; the loop's tick output and its
  mode machine (:mod:`rtdom.runtime.loop`), the state message, the status map, telemetry
  (as :attr:`DaemonMode.code`).
- :class:`EventKind` — what an event reports; the loop queues events of this type and the
  daemon publishes them as :class:`rtdom.transport.messages.EventMsg` unchanged.

Why here, at the bottom: ``control/`` is pure computation and imports neither
``transport/`` nor ``runtime/`` (the layering test says so), yet the dictionary's goal set
takes the goal mode; ``transport/`` defines the wire, ``runtime/`` the loop. A module below
all three, with nothing but enums (no numpy, no imports from rtdom), is the one place all
of them may import. The values are the wire strings (messages carry ``.value``).
"""

from __future__ import annotations

import enum

__all__ = ["DaemonMode", "EventKind", "GoalMode"]


class GoalMode(enum.Enum):
    """How a goal's targets are used (paper, "Goal configuration and mapping").

    - ``SINGLE``: one target feature vector s*.
    - ``SET``: a hidden state given as a set of feature vectors; the controller drives
      toward whichever target gives the smallest motion, and the goal is reached when any
      target is within tolerance.
    - ``SEQUENCE``: targets reached one after the other, in order.
    """

    SINGLE = "single"
    SET = "set"
    SEQUENCE = "sequence"


class DaemonMode(enum.Enum):
    """The daemon's (the controller loop's) mode.

    Published as the value in the state message and the status map; telemetry stores
    :attr:`code`, the position in this order (idle 0, running 1, holding 2, fault 3).
    """

    IDLE = "idle"  # running, arms not servoing toward a goal
    RUNNING = "running"  # closed-loop control toward the active goal (or the policy)
    HOLDING = "holding"  # holding the last joint targets
    FAULT = "fault"  # stopped after a fault; needs ``reset``

    @property
    def code(self) -> int:
        """The mode as a small integer (telemetry column ``mode``); a dict lookup."""
        return _MODE_CODES[self]


_MODE_CODES = {m: i for i, m in enumerate(DaemonMode)}


class EventKind(enum.Enum):
    """What an event (:class:`rtdom.transport.messages.EventMsg`) reports."""

    DEADLINE_MISS = "deadline_miss"  # a stage exceeded its budget; the fallback ran
    OVERRUN = "overrun"  # a whole tick overran its period; cycles were skipped
    FAULT = "fault"  # the daemon entered FAULT, or refused an input
    MODE_CHANGE = "mode_change"
    STALE_FEATURES = "stale_features"  # feature input older than its staleness limit
    GOAL_ACCEPTED = "goal_accepted"
    GOAL_REACHED = "goal_reached"
    GOAL_TIMEOUT = "goal_timeout"
    SAFETY_LIMIT = "safety_limit"  # the safety envelope clamped a command
