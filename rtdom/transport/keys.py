"""Zenoh key expressions of rtdom (DESIGN.md, "Zenoh key expressions").

Every key lives under ``rtdom/{robot}/``; ``robot`` is the config's ``robot`` field (default
``"yumi"``). Robot and feature names are single key chunks: letters, digits, '-' and '_'
only, so that no name can smuggle a wildcard (``*``, ``**``), a separator (``/``) or a
selector (``?``) into a key.

| function | key | kind |
|---|---|---|
| :func:`camera_rgbd` | ``rtdom/{robot}/camera/rgbd`` | pub (shared memory) |
| :func:`features` | ``rtdom/{robot}/features/{name}`` | pub |
| :func:`all_features` | ``rtdom/{robot}/features/*`` | subscription to every feature |
| :func:`goal` | ``rtdom/{robot}/goal`` | queryable |
| :func:`cmd` | ``rtdom/{robot}/cmd`` | queryable |
| :func:`state` | ``rtdom/{robot}/state`` | pub, 30 Hz |
| :func:`events` | ``rtdom/{robot}/events`` | pub |
| :func:`deployment` | ``rtdom/{robot}/**`` | every key of one robot (access control rules) |

The shared-memory channel names are in :mod:`rtdom.transport.channels`, beside the
layouts of their payloads (one place for each name).
"""

from __future__ import annotations

import re

__all__ = [
    "DEFAULT_ROBOT",
    "ROOT",
    "GROUND_TRUTH_FEATURE",
    "check_chunk",
    "camera_rgbd",
    "features",
    "all_features",
    "goal",
    "cmd",
    "state",
    "events",
    "deployment",
]

DEFAULT_ROBOT = "yumi"
ROOT = "rtdom"
#: Feature name of the simulated world's ground-truth marker positions (``rtdom sim``).
GROUND_TRUTH_FEATURE = "gt_markers"
_CHUNK_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_chunk(what: str, value: str) -> str:
    """``value`` if it is a valid single key chunk, else ``ValueError("{what}: …")``."""
    if not isinstance(value, str) or not _CHUNK_RE.fullmatch(value):
        raise ValueError(
            f"{what}: must be 1-64 letters, digits, '-' or '_' (got {value!r}); "
            "wildcards and '/' are not allowed in rtdom names"
        )
    return value


def _key(robot: str, *rest: str) -> str:
    return "/".join((ROOT, check_chunk("robot", robot), *rest))


def camera_rgbd(robot: str = DEFAULT_ROBOT) -> str:
    """RGB-D frames (:class:`~rtdom.transport.messages.RgbdFrameMsg`)."""
    return _key(robot, "camera", "rgbd")


def features(name: str, robot: str = DEFAULT_ROBOT) -> str:
    """One feature extractor's output (:class:`~rtdom.transport.messages.FeatureMsg`)."""
    return _key(robot, "features", check_chunk("feature name", name))


def all_features(robot: str = DEFAULT_ROBOT) -> str:
    """Wildcard over every feature key of ``robot`` (subscriptions and tools only)."""
    return _key(robot, "features", "*")


def goal(robot: str = DEFAULT_ROBOT) -> str:
    """Goal queryable (:class:`~rtdom.transport.messages.GoalRequest` → ``GoalReply``)."""
    return _key(robot, "goal")


def cmd(robot: str = DEFAULT_ROBOT) -> str:
    """Command queryable (:class:`~rtdom.transport.messages.CmdRequest` → ``CmdReply``)."""
    return _key(robot, "cmd")


def state(robot: str = DEFAULT_ROBOT) -> str:
    """Daemon state at 30 Hz (:class:`~rtdom.transport.messages.StateMsg`)."""
    return _key(robot, "state")


def events(robot: str = DEFAULT_ROBOT) -> str:
    """Daemon events (:class:`~rtdom.transport.messages.EventMsg`)."""
    return _key(robot, "events")


def deployment(robot: str = DEFAULT_ROBOT) -> str:
    """Every key of ``robot`` (``rtdom/{robot}/**``): the scope of its access control rules."""
    return _key(robot, "**")
