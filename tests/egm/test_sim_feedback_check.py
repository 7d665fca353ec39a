"""The servo's MuJoCo backend refuses world feedback that is not finite or beyond the limits.

Real shared memory: the test writes ``sim_feedback`` as the world process would and reads
``sim_reference`` as it would; time is a fake monotonic clock handed to the backend, so the
staleness checks never depend on how fast the machine is.
"""

from __future__ import annotations

import contextlib
import math
import os
import uuid
from collections.abc import Callable

import numpy as np
import pytest

from rtdom.hal.base import BackendEvent, Status
from rtdom.hal.egm import FEEDBACK_LIMIT_MARGIN_RAD
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.hal.sim_backend import SimShmBackend
from rtdom.motion.description import ARMS, YUMI
from rtdom.transport import channels
from rtdom.transport.channels import NQ, SIM_FEEDBACK_LEN, SIM_REFERENCE_LEN
from rtdom.transport.shm_channel import ShmChannelReader, ShmChannelWriter

HOME = np.array([HOME_Q_RAD[arm] for arm in ARMS])  # (2, 7) [rad]
STEP_NS = 4_000_000  # one servo cycle at 250 Hz


def _set(index: int, value: float) -> Callable[[np.ndarray], None]:
    def apply(fb: np.ndarray) -> None:
        fb[index] = value

    return apply


#: World feedback the servo must not take: (how to spoil the sample).
BAD = {
    "nan_q": _set(3, math.nan),
    "inf_qd": _set(NQ + 9, math.inf),
    "1e9_rad_q": _set(0, 1e9),
    # right joint_2 (index 7 + 1) beyond its upper limit by the margin and 0.02 rad more.
    "beyond_limit_q": _set(8, YUMI.arm("right").upper_rad[1] + FEEDBACK_LIMIT_MARGIN_RAD + 0.02),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_world_feedback_never_reaches_the_state_and_nothing_is_written(case: str) -> None:
    robot = f"sf{os.getpid()}{uuid.uuid4().hex[:6]}"
    t = [10**12]  # fake monotonic time [ns]
    feedback = ShmChannelWriter(channels.sim_feedback(robot), SIM_FEEDBACK_LEN)
    try:
        fb = np.zeros(SIM_FEEDBACK_LEN)
        fb[:NQ] = HOME.reshape(-1)
        feedback.write(fb, t[0])
        backend = SimShmBackend(robot, feedback_timeout_s=0.05, now_ns=lambda: t[0])
        with backend, ShmChannelReader(channels.sim_reference(robot), SIM_REFERENCE_LEN) as ref:
            assert backend.read() is Status.OK and backend.cycle() is Status.OK
            written = backend.references_written
            backend.events.drain()
            bad = fb.copy()
            BAD[case](bad)
            for _ in range(3):  # the world keeps sending it
                t[0] += STEP_NS
                feedback.write(bad, t[0])
                assert backend.read() is Status.ERROR
                np.testing.assert_array_equal(backend.state.q_rad, HOME)
                assert np.all(np.isfinite(backend.state.qd_rad_s))
                assert not backend.state.valid.any()
                assert backend.arm_status(0) is Status.ERROR  # what joint_state carries
                backend.cycle()
                assert backend.references_written == written  # the world holds its reference
            assert backend.feedback_rejected == 3
            kinds = [kind for _, _, kind in backend.events.drain()]
            assert kinds == [BackendEvent.FEEDBACK_REJECTED]  # once per run
            # A good sample again: taken, re-seeded there, references written again.
            t[0] += STEP_NS
            feedback.write(fb, t[0])
            assert backend.read() is Status.OK and backend.seeded
            assert backend.arm_status(0) is Status.OK and backend.state.valid.all()
            assert backend.cycle() is Status.OK
            assert backend.references_written == written + 1
            out = np.zeros(SIM_REFERENCE_LEN)
            ref.read(out)
            np.testing.assert_allclose(out.reshape(2, 7), HOME, atol=1e-9)
    finally:
        feedback.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(f"/dev/shm/{channels.sim_reference(robot)}")
