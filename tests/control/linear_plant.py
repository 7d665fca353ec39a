"""The linear plant the FO-GPR residual tests share (imported by name: pytest puts this
folder on the path): a 4-D feature answering two 3-D gripper motions."""

from __future__ import annotations

import numpy as np

#: Feature and action dimensions.
D, P = 4, 6
#: The controller's gain and step limit [m] in these tests.
ETA, MAX_STEP_M = 0.1, 0.005
#: The plant's Jacobian at rest: centroid-like rows and one antisymmetric "shape" row.
J_TRUE = np.array(
    [
        [0.5, 0.0, 0.0, 0.5, 0.0, 0.0],
        [0.0, 0.5, 0.0, 0.0, 0.5, 0.0],
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.5],
        [0.6, 0.0, 0.0, -0.6, 0.0, 0.0],
    ]
)
