"""Interoperability with abb-robot-client's own EGM sensor client (the reference library).

``abb_robot_client.egm.EGM`` binds all interfaces on the port it is given; port 0 makes it
an ephemeral one, so the test cannot collide with anything else running.
"""

from __future__ import annotations

import time

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2
from abb_robot_client.egm import EGM

from rtdom.hal.egm_config import EgmEmulatorConfig
from rtdom.hal.egm_emulator import EgmEmulator, KinematicPlant, SessionState

JOINT_ATOL = 2e-3  # rad
Q0 = np.array([0.1, -0.9, 0.25, 0.35, -0.45, 0.55, -0.65])  # distinct per joint


def test_abb_client_reads_feedback_and_its_commands_move_the_arm() -> None:
    egm = EGM(port=0)
    try:
        port = egm.socket.getsockname()[1]
        plant = KinematicPlant({"left": Q0}, arms=("left",), tau_s=0.01)
        cfg = EgmEmulatorConfig(arms=("left",), left_port=port)
        with EgmEmulator(cfg, plant) as emulator:
            ok, state = egm.receive_from_robot(timeout=2.0)
            assert ok and state is not None
            # The client's view of the emulator's feedback: 6 joints + joint 7 as external axis.
            np.testing.assert_allclose(state.joint_angles, np.degrees(Q0[:6]), atol=1e-9)
            np.testing.assert_allclose(state.external_axes, [np.degrees(Q0[6])], atol=1e-9)
            assert state.motors_on and state.rapid_running
            assert state.robot_message.mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING
            target = Q0 + np.array([0.02, 0.04, -0.03, 0.05, -0.06, 0.07, 0.08])
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                ok, state = egm.receive_from_robot(timeout=0.1)
                if not ok:
                    continue
                assert egm.send_to_robot(
                    np.degrees(target[:6]), external_joints=np.degrees(target[6:])
                )
                if np.allclose(plant.read_q("left"), target, atol=JOINT_ATOL / 4):
                    break
            np.testing.assert_allclose(plant.read_q("left"), target, atol=JOINT_ATOL)
            # The planned values the robot reports follow the commands, joint 7 included.
            ok, state = egm.receive_from_robot(timeout=0.5)
            assert ok
            np.testing.assert_allclose(state.joint_angles_planned, np.degrees(target[:6]), atol=0.1)
            np.testing.assert_allclose(
                state.external_axes_planned, np.degrees(target[6:]), atol=0.1
            )
            assert emulator.state("left") is SessionState.RUNNING
            assert emulator.stats("left").out_of_bounds == 0
    finally:
        egm.close()
