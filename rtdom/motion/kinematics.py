"""YuMi forward kinematics, Jacobians and TCP inverse kinematics on pinocchio.

The pinocchio model is built from :func:`rtdom.motion.description.urdf_xml` (the one robot
table), so it agrees with the MuJoCo model built from the same table. Everything here is
expressed in the robot base frame ``yumi_base_link``: the URDF's ``world_joint`` (the base
sits :data:`~rtdom.motion.description.BASE_HEIGHT_M` above the URDF world) is removed
before any result leaves this module, so callers never see the URDF world.

Per-arm joint vectors are in ABB order (joint_1 … joint_7) [rad]; the physical chain order
(1, 2, 7, 3, 4, 5, 6) is internal. Each arm gets its own reduced 7-DOF pinocchio model (the
other arm's joints locked), so a solve for one arm never touches the other arm's chain.

Threading and rate: a :class:`YumiKinematics` owns its pinocchio ``Data`` and numpy work
buffers, preallocated in ``__init__`` (the only per-iteration temporaries left are the few
small arrays pinocchio's Python bindings and LAPACK's ``solve`` return); it is **not**
thread-safe. The controller daemon creates one instance and calls
:meth:`YumiKinematics.ik` once per arm per tick on the control thread (30 Hz); other
threads (tests, tools, the servo) make their own instance.

Length: just over 500 lines: the one kinematics class and its preallocated per-arm buffers
(no allocation in the hot path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin

from rtdom.motion.config import IKConfig
from rtdom.motion.description import (
    CHAIN_TO_ABB,
    N_ARM_JOINTS,
    YUMI,
    RobotSpec,
    rpy_to_matrix,
    urdf_xml,
)

Frame = Literal["tcp", "flange"]
FRAMES: tuple[str, ...] = ("tcp", "flange")
BASE_FRAME = "yumi_base_link"

#: Active-set passes per DLS step (joints at a limit removed, step recomputed).
_ACTIVE_SET_PASSES = 3
#: A joint within this of a limit counts as at the limit [rad].
_LIMIT_EPS_RAD = 1e-9
#: Regularisation of the null-space projector's Gram matrix [m²]: small enough that the
#: projector is exact to ~1e-6 at the smallest singular values that matter (~1e-2 m).
_NULLSPACE_EPS = 1e-10
#: A solve attempt ends when its cost has not fallen below this fraction of the reference
#: cost for :data:`_STALL_ITERATIONS` iterations.
_STALL_RATIO = 0.98
_STALL_ITERATIONS = 15
#: Uniform in-limit draws screened by FK error to seed each restart.
_RESTART_CANDIDATES = 32

#: Comfortable posture per arm, ABB order (joint_1 … joint_7) [rad]. Each TCP sits at
#: :data:`COMFORT_TCP_M` (0.40 m in front of the base, ±0.15 m to the side: the cloth's grasped
#: corners are 0.3 m apart; 0.25 m up) with the gripper pointing down (the default
#: ``IKConfig.tcp_rpy_rad``), elbow out. Found offline as the configuration of that TCP pose
#: closest to the middle of every joint's range (normalised by the half range), rounded to
#: 1 mrad; the arms are near mirror images (joints 1, 4, 6, 7 change sign; the
#: table's shoulder mounts differ by ~3 mrad). The IK's null-space
#: term pulls toward it; with the orientation held that mostly sets the redundant arm angle.
COMFORT_POSTURE_RAD: dict[str, tuple[float, ...]] = {
    "left": (0.125, -0.498, 0.824, 1.349, 0.522, 2.128, 0.330),
    "right": (-0.127, -0.498, 0.824, -1.349, 0.523, -2.127, -0.331),
}
#: TCP position of :data:`COMFORT_POSTURE_RAD` in the base frame [m] (to ~1 mm).
COMFORT_TCP_M: dict[str, tuple[float, float, float]] = {
    "left": (0.40, 0.15, 0.25),
    "right": (0.40, -0.15, 0.25),
}


@dataclass(frozen=True)
class IKResult:
    """The outcome of one IK solve.

    ``q_rad`` (7,) is always within the joint limits, ABB order [rad]; when ``converged`` is
    False it is the best feasible configuration found. Errors are measured at ``q_rad``: TCP
    position [m] and TCP orientation angle [rad] (0 when the solve was position-only).
    ``iterations`` counts the DLS iterations over all attempts (seed plus restarts).
    """

    q_rad: np.ndarray
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    iterations: int


class _TaskBuffers:
    """Preallocated arrays of one task size (``rows`` = 3 or 6) for the DLS step."""

    def __init__(self, rows: int, n: int) -> None:
        self.A = np.zeros((rows, n))  # weighted task Jacobian, locked joints' columns zeroed
        self.M = np.zeros((rows, rows))  # A·Aᵀ + damping·I
        self.Mn = np.zeros((rows, rows))  # A·Aᵀ + tiny·I (null-space projector)
        self.Az = np.zeros(rows)
        self.y = np.zeros(rows)
        self.eye = np.eye(rows)


class _ArmModel:
    """Pinocchio model, data and preallocated buffers of one arm (chain order internally)."""

    def __init__(self, full: pin.Model, arm: str, spec: RobotSpec) -> None:
        other = [a for a in spec.arms if a != arm]
        lock = [full.getJointId(f"{o}/joint_{n}") for o in other for n in range(1, 8)]
        self.model: pin.Model = pin.buildReducedModel(full, lock, pin.neutral(full))
        self.data: pin.Data = self.model.createData()
        if self.model.nq != N_ARM_JOINTS or self.model.nv != N_ARM_JOINTS:
            raise RuntimeError(f"{arm}: reduced model has nq={self.model.nq}, expected 7")
        # Model q index of each ABB-numbered joint (ABB order). The table's CHAIN_TO_ABB
        # must agree; a mismatch would silently scramble every joint vector.
        q_index = np.array(
            [
                self.model.joints[self.model.getJointId(f"{arm}/joint_{n}")].idx_q
                for n in range(1, 8)
            ],
            dtype=np.intp,
        )
        if not np.array_equal(q_index, CHAIN_TO_ABB):
            raise RuntimeError(f"{arm}: pinocchio joint order {q_index} != table {CHAIN_TO_ABB}")
        # q_model = q_abb[abb_to_model]; q_abb = q_model[model_to_abb].
        self.abb_to_model = np.argsort(q_index).astype(np.intp)
        self.model_to_abb = q_index
        self.frame_id = {
            "tcp": self.model.getFrameId(f"{arm}/tcp"),
            "flange": self.model.getFrameId(f"{arm}/flange"),
        }
        for name, fid in self.frame_id.items():
            if fid >= self.model.nframes:
                raise RuntimeError(f"{arm}/{name}: frame missing from the URDF")
        base_id = self.model.getFrameId(BASE_FRAME)
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        T_world_base = self.data.oMf[base_id]
        # R_base_world and p_world_base: T_base_x = T_world_base^-1 · T_world_x.
        self.R_bw = np.ascontiguousarray(T_world_base.rotation.T)
        self.p_wb = np.array(T_world_base.translation)

        arm_spec = spec.arm(arm)
        self.lower_abb = arm_spec.lower_rad
        self.upper_abb = arm_spec.upper_rad
        self.lower = self.lower_abb[self.abb_to_model].copy()
        self.upper = self.upper_abb[self.abb_to_model].copy()
        # A joint within _LIMIT_EPS_RAD of a limit counts as at it (model order).
        self.lower_in = self.lower + _LIMIT_EPS_RAD
        self.upper_in = self.upper - _LIMIT_EPS_RAD
        self.comfort_abb = np.array(COMFORT_POSTURE_RAD[arm], dtype=float)
        self.comfort = self.comfort_abb[self.abb_to_model].copy()

        # Work buffers for the hot path (model order).
        n = N_ARM_JOINTS
        self.q = np.zeros(n)
        self.q_best = np.zeros(n)
        self.dq = np.zeros(n)
        self.z = np.zeros(n)
        self.free = np.ones(n)
        self.J = np.zeros((6, n))  # base frame, LOCAL_WORLD_ALIGNED, model order
        # Task-space buffers for the 6-row (position + orientation) and 3-row
        # (position-only) solves; separate arrays keep every `out=` contiguous.
        self.task = {rows: _TaskBuffers(rows, n) for rows in (3, 6)}
        self.e = np.zeros(6)
        self.p = np.zeros(3)
        self.p_tmp = np.zeros(3)
        self.R = np.zeros((3, 3))
        self.R_err = np.zeros((3, 3))
        self.q_keep = np.zeros(n)
        self.at_hi = np.zeros(n, dtype=bool)
        self.at_lo = np.zeros(n, dtype=bool)
        self.pushes = np.zeros(n, dtype=bool)
        self.blocked = np.zeros(n, dtype=bool)

    def set_q(self, q_abb: np.ndarray) -> None:
        np.take(q_abb, self.abb_to_model, out=self.q)

    def pose(self, frame_id: int) -> None:
        """Forward kinematics at ``self.q`` → ``self.R``, ``self.p`` in the base frame."""
        pin.forwardKinematics(self.model, self.data, self.q)
        self._read_pose(frame_id)

    def pose_and_jacobian(self, frame_id: int) -> None:
        """``self.R``, ``self.p`` and ``self.J`` (base frame, model order) at ``self.q``."""
        # computeFrameJacobian runs the forward kinematics of the frame's support chain and
        # updates data.oMf[frame_id], so one call gives both pose and Jacobian.
        J_world = pin.computeFrameJacobian(
            self.model, self.data, self.q, frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        np.matmul(self.R_bw, J_world[:3], out=self.J[:3])
        np.matmul(self.R_bw, J_world[3:], out=self.J[3:])
        self._read_pose(frame_id)

    def _read_pose(self, frame_id: int) -> None:
        oMf = pin.updateFramePlacement(self.model, self.data, frame_id)
        np.matmul(self.R_bw, oMf.rotation, out=self.R)
        np.subtract(oMf.translation, self.p_wb, out=self.p_tmp)
        np.matmul(self.R_bw, self.p_tmp, out=self.p)


class YumiKinematics:
    """FK, Jacobians and damped-least-squares TCP IK for both YuMi arms (base frame).

    Build once (it parses the URDF and preallocates); see the module docstring for the
    threading rule. ``config`` sets the IK tuning (:class:`~rtdom.motion.config.IKConfig`).
    """

    def __init__(self, config: IKConfig | None = None, *, spec: RobotSpec = YUMI) -> None:
        self.config = config if config is not None else IKConfig()
        self._full = pin.buildModelFromXML(urdf_xml(spec))
        self._arms = {arm: _ArmModel(self._full, arm, spec) for arm in spec.arms}
        self._R_hold = rpy_to_matrix(self.config.tcp_rpy_rad)
        self._R_target = np.zeros((3, 3))
        self._p_target = np.zeros(3)
        self._q_seed = np.zeros(N_ARM_JOINTS)
        # Restart seeds when the caller passes no generator: fixed seed, so runs repeat.
        self._rng = np.random.default_rng(0x7D0)

    # ------------------------------------------------------------------ helpers
    @property
    def arms(self) -> tuple[str, ...]:
        return tuple(self._arms)

    def _arm(self, arm: str) -> _ArmModel:
        try:
            return self._arms[arm]
        except (KeyError, TypeError):
            raise ValueError(
                f"arm: unknown arm {arm!r}; valid arms: {', '.join(self._arms)}"
            ) from None

    def _frame_id(self, a: _ArmModel, frame: str) -> int:
        try:
            return a.frame_id[frame]
        except (KeyError, TypeError):
            raise ValueError(
                f"frame: unknown frame {frame!r}; valid frames: {', '.join(FRAMES)}"
            ) from None

    @staticmethod
    def _vector(name: str, value: object, size: int) -> np.ndarray:
        try:
            v = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: must be an array of {size} numbers") from None
        if v.shape != (size,):
            raise ValueError(f"{name}: must have shape ({size},), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: must be finite, got {v.tolist()}")
        return v

    @staticmethod
    def _rotation(name: str, value: object) -> np.ndarray:
        try:
            R = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: must be a 3x3 rotation matrix") from None
        if R.shape != (3, 3):
            raise ValueError(f"{name}: must have shape (3, 3), got {R.shape}")
        if not np.all(np.isfinite(R)):
            raise ValueError(f"{name}: must be finite")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0.0:
            raise ValueError(f"{name}: must be a rotation matrix (orthonormal, det +1)")
        return R

    def lower_rad(self, arm: str) -> np.ndarray:
        """Lower joint limits of ``arm``, ABB order [rad] (a copy)."""
        return self._arm(arm).lower_abb.copy()

    def upper_rad(self, arm: str) -> np.ndarray:
        """Upper joint limits of ``arm``, ABB order [rad] (a copy)."""
        return self._arm(arm).upper_abb.copy()

    def comfort_posture(self, arm: str) -> np.ndarray:
        """The posture the IK's null-space term pulls toward, ABB order [rad] (a copy)."""
        return self._arm(arm).comfort_abb.copy()

    @property
    def R_hold(self) -> np.ndarray:
        """TCP orientation IK holds when no ``R_target`` is given, base frame (a copy)."""
        return self._R_hold.copy()

    # ------------------------------------------------------------------ kinematics
    def fk(self, arm: str, q_rad: np.ndarray, frame: Frame = "tcp") -> np.ndarray:
        """T_base_frame (4×4, [m]) of ``{arm}/{frame}`` at joint vector ``q_rad`` (ABB order).

        ``frame`` is ``"tcp"`` or ``"flange"``. Returns a new array.
        """
        a = self._arm(arm)
        fid = self._frame_id(a, frame)
        a.set_q(self._vector("q_rad", q_rad, N_ARM_JOINTS))
        a.pose(fid)
        T = np.eye(4)
        T[:3, :3] = a.R
        T[:3, 3] = a.p
        return T

    def jacobian(self, arm: str, q_rad: np.ndarray, frame: Frame = "tcp") -> np.ndarray:
        """Frame Jacobian (6×7) of ``{arm}/{frame}`` at ``q_rad``: rows 0-2 the linear
        velocity of the frame origin [m/s per rad/s], rows 3-5 the angular velocity
        [rad/s per rad/s], both in base-frame axes (pinocchio's LOCAL_WORLD_ALIGNED);
        columns in ABB order. Returns a new array.
        """
        a = self._arm(arm)
        fid = self._frame_id(a, frame)
        a.set_q(self._vector("q_rad", q_rad, N_ARM_JOINTS))
        a.pose_and_jacobian(fid)
        return np.take(a.J, a.model_to_abb, axis=1)

    # ------------------------------------------------------------------ inverse kinematics
    def ik(
        self,
        arm: str,
        p_target_m: np.ndarray,
        q_seed_rad: np.ndarray,
        R_target: np.ndarray | None = None,
        *,
        restarts: int = 0,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """Joint vector placing ``{arm}/tcp`` at ``p_target_m`` (base frame [m]).

        The TCP orientation is held at ``R_target`` (3×3, base frame) if given, else at
        ``IKConfig.tcp_rpy_rad``; with ``IKConfig.orientation_weight_m == 0`` the solve is
        position-only and the orientation is free. Damped least squares from ``q_seed_rad``
        (ABB order [rad]; clamped into the limits first) with joints at a limit that the
        step would push further out locked for that iteration, a null-space pull toward
        :meth:`comfort_posture`, the step capped at ``IKConfig.max_step_rad`` and every
        iterate clamped into the limits. Converged means position error ≤
        ``tolerance_m`` and (unless position-only) orientation error ≤
        ``orientation_tolerance_rad``.

        If the seed's solve does not converge, up to ``restarts`` more solves start from
        the best (by FK error) of :data:`_RESTART_CANDIDATES` configurations drawn
        uniformly within the limits from ``rng`` (else from this instance's fixed-seed
        generator, so a sequence of calls repeats run to run). The daemon's per-tick solve
        from the current joints needs none; cold solves far from the seed do. The best
        iterate over all attempts is returned; an unreachable target gives the best
        feasible solution with ``converged=False``. Raises ValueError naming the argument
        for a bad arm, shape, non-finite value, non-rotation ``R_target`` or bad
        ``restarts``/``rng``. Runs on the control thread, once per arm per 30 Hz tick.
        """
        a = self._arm(arm)
        np.copyto(self._p_target, self._vector("p_target_m", p_target_m, 3))
        np.copyto(self._q_seed, self._vector("q_seed_rad", q_seed_rad, N_ARM_JOINTS))
        if R_target is None:
            np.copyto(self._R_target, self._R_hold)
        else:
            np.copyto(self._R_target, self._rotation("R_target", R_target))
        if isinstance(restarts, bool) or not isinstance(restarts, int | np.integer):
            raise ValueError(f"restarts: must be an integer, got {restarts!r}")
        if restarts < 0:
            raise ValueError(f"restarts: must be >= 0, got {restarts}")
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: must be a numpy.random.Generator or None, got {rng!r}")
        gen = rng if rng is not None else self._rng

        a.set_q(self._q_seed)
        converged, err_p, err_o, iterations, cost = self._solve(a)
        np.copyto(a.q_keep, a.q_best)
        for _ in range(restarts):
            if converged:
                break
            self._restart_seed(a, gen)
            c_conv, c_err_p, c_err_o, c_iter, c_cost = self._solve(a)
            iterations += c_iter
            if c_conv or c_cost < cost:
                converged, err_p, err_o, cost = c_conv, c_err_p, c_err_o, c_cost
                np.copyto(a.q_keep, a.q_best)
        # Iterates are clamped already; the final clip makes "within limits" exact even
        # against rounding in the reorder.
        q_abb = np.clip(a.q_keep[a.model_to_abb], a.lower_abb, a.upper_abb)
        return IKResult(
            q_rad=q_abb,
            converged=converged,
            position_error_m=err_p,
            orientation_error_rad=err_o,
            iterations=iterations,
        )

    def _error(self, a: _ArmModel, rows: int, w: float) -> tuple[float, float, float]:
        """Task error at the pose in ``a.R``, ``a.p`` into ``a.e`` (orientation part weighted).

        Returns (position error [m], orientation error [rad], cost [m²]).
        """
        np.subtract(self._p_target, a.p, out=a.e[:3])
        err_p = float(np.linalg.norm(a.e[:3]))
        err_o = 0.0
        if rows == 6:
            np.matmul(self._R_target, a.R.T, out=a.R_err)
            # Rotation vector of R_target·Rᵀ: the base-frame angular velocity that turns
            # the TCP onto the target orientation in unit time.
            a.e[3:] = pin.log3(a.R_err)
            err_o = float(np.linalg.norm(a.e[3:]))
            a.e[3:] *= w
        return err_p, err_o, err_p * err_p + (w * err_o) ** 2

    def _restart_seed(self, a: _ArmModel, gen: np.random.Generator) -> None:
        """Put into ``a.q`` the best of :data:`_RESTART_CANDIDATES` uniform in-limit draws.

        Screening candidates by their FK error is ~100× cheaper than a solve and starts
        the restart near the target's branch (elbow, wrist flip) rather than anywhere.
        """
        cfg = self.config
        w = cfg.orientation_weight_m
        rows = 6 if w > 0.0 else 3
        fid = a.frame_id["tcp"]
        candidates = gen.uniform(a.lower, a.upper, size=(_RESTART_CANDIDATES, N_ARM_JOINTS))
        best_cost = math.inf
        for cand in candidates:
            np.copyto(a.q, cand)
            a.pose(fid)
            cost = self._error(a, rows, w)[2]
            if cost < best_cost:
                best_cost = cost
                np.copyto(a.q_best, cand)
        np.copyto(a.q, a.q_best)

    def _solve(self, a: _ArmModel) -> tuple[bool, float, float, int, float]:
        """One DLS solve from ``a.q`` (model order); the best iterate ends in ``a.q_best``.

        Stops on convergence, at ``IKConfig.max_iterations``, or when the cost has not
        dropped by :data:`_STALL_RATIO` in :data:`_STALL_ITERATIONS` iterations (a local
        minimum against the joint limits: more iterations would not help, a restart may).
        Returns (converged, position error [m], orientation error [rad], iterations, cost)
        of the best iterate, cost = position error² + (weight · orientation error)² [m²].
        """
        cfg = self.config
        w = cfg.orientation_weight_m
        rows = 6 if w > 0.0 else 3
        fid = a.frame_id["tcp"]
        np.clip(a.q, a.lower, a.upper, out=a.q)
        best_cost = best_p = best_o = math.inf
        stall_ref, stall_count = math.inf, 0
        converged = False
        iterations = 0
        while True:
            a.pose_and_jacobian(fid)
            err_p, err_o, cost = self._error(a, rows, w)
            if err_p <= cfg.tolerance_m and (rows == 3 or err_o <= cfg.orientation_tolerance_rad):
                converged = True
                best_cost, best_p, best_o = cost, err_p, err_o
                np.copyto(a.q_best, a.q)
                break
            if cost < best_cost:
                best_cost, best_p, best_o = cost, err_p, err_o
                np.copyto(a.q_best, a.q)
            if cost < _STALL_RATIO * stall_ref:
                stall_ref, stall_count = cost, 0
            else:
                stall_count += 1
            if iterations >= cfg.max_iterations or stall_count >= _STALL_ITERATIONS:
                break
            iterations += 1
            self._step(a, rows, w)
            np.add(a.q, a.dq, out=a.q)
            np.clip(a.q, a.lower, a.upper, out=a.q)
        return converged, best_p, best_o, iterations, best_cost

    def _step(self, a: _ArmModel, rows: int, w: float) -> None:
        """One damped-least-squares step into ``a.dq`` (model order) at ``a.q``.

        Task: ``A·dq = e`` with A = [J_v; w·J_ω] and e = [p error; w·rotation vector]
        (3 rows when position-only). Null space: ``z = gain·(comfort − q)`` projected with
        the (nearly) exact projector I − A⁺A, so the posture pull does not leak into the
        task the way a damped projector would. Joints sitting at a limit that the step
        pushes outward are removed from A and z and the step is recomputed (at most
        :data:`_ACTIVE_SET_PASSES` times), so a clamped joint does not stall the others.
        """
        cfg = self.config
        t = a.task[rows]
        A = t.A
        e = a.e[:rows]
        np.copyto(A[:3], a.J[:3])
        if rows == 6:
            np.multiply(a.J[3:], w, out=A[3:])
        np.subtract(a.comfort, a.q, out=a.z)
        a.z *= cfg.nullspace_gain
        a.free.fill(1.0)
        for _ in range(_ACTIVE_SET_PASSES):
            np.multiply(A, a.free, out=A)
            np.multiply(a.z, a.free, out=a.z)
            np.matmul(A, A.T, out=t.M)
            np.copyto(t.Mn, t.M)
            t.M += cfg.damping * t.eye
            t.Mn += _NULLSPACE_EPS * t.eye
            # dq = Aᵀ·M⁻¹·e + (z − Aᵀ·Mn⁻¹·A·z)
            np.matmul(A, a.z, out=t.Az)
            np.subtract(np.linalg.solve(t.M, e), np.linalg.solve(t.Mn, t.Az), out=t.y)
            np.matmul(t.y, A, out=a.dq)
            a.dq += a.z
            # Joints at a limit (within rounding) that the step pushes further out. Locked
            # joints have dq == 0 exactly, so the strict comparisons skip them.
            np.greater_equal(a.q, a.upper_in, out=a.at_hi)
            np.greater(a.dq, 0.0, out=a.pushes)
            np.logical_and(a.at_hi, a.pushes, out=a.blocked)
            np.less_equal(a.q, a.lower_in, out=a.at_lo)
            np.less(a.dq, 0.0, out=a.pushes)
            np.logical_and(a.at_lo, a.pushes, out=a.at_lo)
            np.logical_or(a.blocked, a.at_lo, out=a.blocked)
            if not a.blocked.any():
                break
            a.free[a.blocked] = 0.0
        a.dq *= a.free
        largest = float(np.max(np.abs(a.dq)))
        if largest > cfg.max_step_rad:
            a.dq *= cfg.max_step_rad / largest
