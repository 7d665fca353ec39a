"""Payload layouts of the shared-memory channels between the daemon, the servo and the sim.

All channels are :mod:`rtdom.transport.shm_channel` latest-value seqlock channels of float64.
Joint vectors are per arm in ABB order (joint_1 … joint_7) [rad], left arm first.

=================  ===================  =====================================================
channel            writer → reader      payload (float64)
=================  ===================  =====================================================
joint_targets      daemon → servo       [0:14] q_target_rad (left, right); [14] command
joint_state        servo → daemon       [0:14] q_rad; [14:28] qd_rad_s; [28:30] status per arm
                                        (:class:`rtdom.hal.base.Status` value); [30] servo
                                        cycle count; [31] 1.0 if the servo is stopping
sim_reference      servo → sim world    [0:14] q_reference_rad (the newest Ruckig setpoint)
sim_feedback       sim world → servo    [0:14] q_rad; [14:28] qd_rad_s; [28] sim time [s]
=================  ===================  =====================================================

Channel names: :func:`joint_targets`, :func:`joint_state`, :func:`sim_reference`,
:func:`sim_feedback` (``rtdom_{robot}_{channel}``, ``robot`` one key chunk as in
:mod:`rtdom.transport.keys`); this module is the one place that spells them.

The write stamp of every channel is ``time.monotonic_ns()`` of the writer (one clock for all
processes on one host), so readers judge staleness from it.
"""

from __future__ import annotations

import enum

from rtdom.transport.keys import ROOT, check_chunk

N_ARMS = 2
N_JOINTS = 7
NQ = N_ARMS * N_JOINTS  # 14

TARGETS_LEN = NQ + 1
TARGETS_COMMAND = NQ

STATE_LEN = 2 * NQ + N_ARMS + 2
STATE_Q = slice(0, NQ)
STATE_QD = slice(NQ, 2 * NQ)
STATE_STATUS = slice(2 * NQ, 2 * NQ + N_ARMS)
STATE_CYCLES = 2 * NQ + N_ARMS
STATE_STOPPING = STATE_CYCLES + 1

SIM_REFERENCE_LEN = NQ
SIM_FEEDBACK_LEN = 2 * NQ + 1
SIM_FEEDBACK_Q = slice(0, NQ)
SIM_FEEDBACK_QD = slice(NQ, 2 * NQ)
SIM_FEEDBACK_TIME = 2 * NQ


class ServoCommand(enum.IntEnum):
    """The command word of the joint_targets channel."""

    TRACK = 0  # follow q_target through Ruckig
    STOP = 1  # ignore q_target; brake to rest through Ruckig (velocity interface, zero target)


def joint_targets(robot: str) -> str:
    """Shared-memory name of the joint targets channel, daemon → servo."""
    return f"{ROOT}_{check_chunk('robot', robot)}_joint_targets"


def joint_state(robot: str) -> str:
    """Shared-memory name of the joint state channel, servo → daemon."""
    return f"{ROOT}_{check_chunk('robot', robot)}_joint_state"


def sim_reference(robot: str) -> str:
    """Shared-memory name of the sim reference channel, servo → sim world."""
    return f"{ROOT}_{check_chunk('robot', robot)}_sim_reference"


def sim_feedback(robot: str) -> str:
    """Shared-memory name of the sim feedback channel, sim world → servo."""
    return f"{ROOT}_{check_chunk('robot', robot)}_sim_feedback"
