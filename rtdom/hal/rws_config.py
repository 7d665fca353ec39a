"""Config section of the YuMi controller's Robot Web Services (RWS): ``rtdom robot ...``.

RWS is the controller's HTTP interface (HTTP digest authentication). rtdom uses it only
outside the control loop, to read the controller's state and to start and stop the EGM
routine of ``robot/rapid/`` (:mod:`rtdom.hal.rws`); the loop itself talks EGM.

The credentials default to ABB's factory user ``Default User`` with password ``robotics``,
which every IRC5 controller ships with; a site that changed them sets them here.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from rtdom.schema import param

__all__ = ["RwsConfig"]


@dataclass(frozen=True)
class RwsConfig:
    """Where the controller's RWS answers, who rtdom logs in as, and its RAPID task names."""

    host: str = param(
        "127.0.0.1",
        "IPv4 address of the controller's RWS (127.0.0.1 = a RobotStudio virtual controller; "
        "the YuMi's service port is 192.168.125.1)",
    )
    port: int = param(80, "TCP port of RWS", ge=1, le=65535)
    username: str = param("Default User", "RWS user (ABB's factory default user)")
    password: str = param("robotics", "RWS password (the factory default of 'Default User')")
    timeout_s: float = param(
        3.0, "each RWS request fails after this long without an answer [s]", gt=0.0, le=60.0
    )
    left_task: str = param("T_ROB_L", "RAPID task running EgmJointL.mod (left arm, rob_l)")
    right_task: str = param("T_ROB_R", "RAPID task running EgmJointR.mod (right arm, rob_r)")

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def task(self, arm: str) -> str:
        return self.left_task if arm == "left" else self.right_task

    def validate(self) -> None:
        try:
            ipaddress.IPv4Address(self.host)
        except ValueError:
            raise ValueError(f"host: must be an IPv4 address (got {self.host!r})") from None
        if not self.username:
            raise ValueError("username: must not be empty")
        for field, task in (("left_task", self.left_task), ("right_task", self.right_task)):
            if not task.replace("_", "").isalnum():
                raise ValueError(f"{field}: must be a RAPID task name (got {task!r})")
        if self.left_task == self.right_task:
            raise ValueError(f"right_task: must differ from left_task (both {self.left_task!r})")
