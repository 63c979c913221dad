"""The scripted experts' machinery: end-effector targets and weighted damped least-squares IK.

:class:`KitchenExpert` acts on ``obs["state"]`` alone: it keeps its own copy of the kitchen model, places
the appliances from the state's layout, and drives the ``end_effector`` site towards a :class:`Target`
per step (Jacobian from ``mj_jacSite``, a null-space pull towards the kitchen's start posture, gravity
feed-forward). The task experts (:mod:`raea.sim.kitchen.expert`) are phase machines that choose the
target.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from raea.sim.base import SimError
from raea.sim.kitchen.scene import Layout
from raea.sim.kitchen.tasks import GYM_STATE_DIM, HOME_QPOS, STATE_DIM, check_task, model_path
from raea.sim.mujoco_render import mujoco

ACTION_SCALE = 2.0
"""gymnasium-robotics' ``FrankaRobot``: action * 2 = joint velocity (rad/s or m/s)."""

DT = 0.08
"""Seconds per action (frame_skip 40 x 2 ms)."""

STEP_GAIN = ACTION_SCALE * DT
"""Position-target lead per unit action (0.16 rad or m)."""

OPEN, CLOSE = 1.0, -1.0
"""Finger actions: full speed open / closed (the finger targets are clipped to 0..4 cm)."""

UP = np.array([0.0, 0.0, 1.0])


def frame(approach: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """The ``end_effector`` site orientation whose z axis is ``approach`` and whose y axis (the fingers'
    travel) is ``fingers`` made orthogonal to it; x completes the frame."""
    z = approach / np.linalg.norm(approach)
    y = fingers - z * float(fingers @ z)
    y = y / np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=np.float64), float(angle))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


_FLIP = np.diag([-1.0, -1.0, 1.0])


def nearest_grip(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """``target`` or ``target`` turned half a turn about its approach axis, whichever is nearer to
    ``current``: the two fingers are alike, so both grasp the same way."""
    return target if float(target[:, 1] @ current[:, 1]) >= 0.0 else target @ _FLIP


def rot_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that takes orientation ``current`` to ``target``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class Target:
    """Where the expert sends the ``end_effector`` site in one step.

    Attributes:
        pos: ``(3,)`` world position.
        mat: ``(3, 3)`` orientation (see :func:`frame`).
        grip: finger action, :data:`OPEN` or :data:`CLOSE`.
        weights: how much the orientation error about the target's own x, y and z axes counts
            (x is up for a horizontal approach, y the finger travel, z the approach): a vertical handle
            bar leaves the yaw about x nearly free.
    """

    __slots__ = ("grip", "mat", "pos", "weights")

    def __init__(
        self,
        pos: np.ndarray,
        mat: np.ndarray,
        grip: float,
        weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> None:
        self.pos, self.mat, self.grip, self.weights = pos, mat, grip, np.asarray(weights, dtype=np.float64)


class KitchenExpert:
    """A scripted expert for one kitchen task that acts on ``obs["state"]`` alone.

    It keeps its own copy of the kitchen model, places the appliances from the state's layout, and drives
    the ``end_effector`` site with weighted damped least-squares IK (Jacobian from ``mj_jacSite``, a
    null-space pull towards the kitchen's start posture, gravity feed-forward) through a task-specific
    phase machine whose waypoints are relative to the appliance's handle; a phase ends when its waypoint
    is reached (or after a step budget).

    Args:
        task: one of :data:`TASKS`.
        model: a kitchen ``MjModel`` in its default placement, used as the expert's own (default: load
            gymnasium-robotics' XML).
    """

    LIN_STEP = 0.03  # metres: the largest Cartesian step asked of the IK per action
    ROT_STEP = 0.15  # radians per action
    DAMPING = 0.03
    GAIN = 1.3  # the position servos reach ~70% of the commanded lead within one action
    NULL_GAIN = 0.05

    def __init__(self, task: str, model: Any = None) -> None:
        self.task = check_task(task)
        self.model = model if model is not None else mujoco.MjModel.from_xml_path(model_path())
        self.data = mujoco.MjData(self.model)
        self._layout = Layout(self.model)
        m = self.model
        self._site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._kp = m.actuator_gainprm[:7, 0].copy()
        self._q_low = m.jnt_range[:7, 0] + 0.05
        self._q_high = m.jnt_range[:7, 1] - 0.05
        self._q_home = np.asarray(HOME_QPOS[:7], dtype=np.float64)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self.reset()

    def reset(self) -> None:
        """Starts a new episode: back to the first phase."""
        self.phase = 0
        self.phase_steps = 0
        self.steps = 0
        self.memo: dict[str, Any] = {}

    # -- the scene, from the state -------------------------------------------------------------------

    def _load(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (STATE_DIM,):
            raise SimError(f"expected a Franka Kitchen state of {STATE_DIM} values, got shape {s.shape}")
        layout = s[GYM_STATE_DIM:]
        if not np.array_equal(layout, self._layout.current):
            self._layout.apply(layout)
        d = self.data
        d.qpos[:9], d.qvel[:9] = s[0:9], s[9:18]
        d.qpos[9:], d.qvel[9:] = s[18:39], s[39:59]
        mujoco.mj_forward(self.model, d)

    def site(self, name: str) -> np.ndarray:
        return self.data.site(name).xpos.copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_mat(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def joint(self, name: str) -> float:
        return float(self.data.joint(name).qpos[0])

    @property
    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._site].copy()

    @property
    def ee_mat(self) -> np.ndarray:
        return self.data.site_xmat[self._site].reshape(3, 3).copy()

    def fingers(self) -> float:
        """The gripper's opening (both fingers, metres)."""
        return float(self.data.qpos[7] + self.data.qpos[8])

    # -- control -------------------------------------------------------------------------------------

    def act(self, obs: dict | np.ndarray) -> np.ndarray:
        """The action for ``obs`` (a dict with ``"state"``, or the state vector itself)."""
        self._load(obs["state"] if isinstance(obs, dict) else obs)
        target = self._command()
        self.steps += 1
        self.phase_steps += 1
        return self._ik(target)

    def _advance(self) -> None:
        self.phase += 1
        self.phase_steps = 0

    def _error(self, target: Target) -> tuple[float, float]:
        """Position error (m) and weighted orientation error (rad) of the site from ``target``."""
        mat = nearest_grip(target.mat, self.ee_mat)
        rot = target.weights * (mat.T @ rot_error(mat, self.ee_mat))
        return float(np.linalg.norm(target.pos - self.ee_pos)), float(np.linalg.norm(rot))

    def _reached(self, target: Target, tol: float = 0.015, rot_tol: float = 0.1) -> bool:
        pos_err, rot_err = self._error(target)
        return pos_err <= tol and rot_err <= rot_tol

    def _ik(self, target: Target) -> np.ndarray:
        m, d = self.model, self.data
        err_p = target.pos - self.ee_pos
        n = float(np.linalg.norm(err_p))
        if n > self.LIN_STEP:
            err_p *= self.LIN_STEP / n
        mat = nearest_grip(target.mat, self.ee_mat)
        err_r = target.weights * (mat.T @ rot_error(mat, self.ee_mat))
        n = float(np.linalg.norm(err_r))
        if n > self.ROT_STEP:
            err_r *= self.ROT_STEP / n
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._site)
        jac = np.vstack([self._jacp[:, :7], target.weights[:, None] * (mat.T @ self._jacr[:, :7])])
        dq = self._solve(jac, np.concatenate([err_p, err_r]), d.qpos[:7].copy())
        move = self.GAIN * dq / STEP_GAIN
        hold = np.clip(d.qfrc_bias[:7] / (self._kp * STEP_GAIN), -0.5, 0.5)  # gravity feed-forward
        room = (1.0 - np.abs(hold)) / np.maximum(np.abs(move), 1e-9)
        move *= min(1.0, float(room.min()))  # slow down along the same direction rather than clip
        action = np.empty(9)
        action[:7] = move + hold
        action[7:] = target.grip
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _solve(self, jac: np.ndarray, err: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Damped least squares with a null-space pull home; a joint that would pass its limit is held
        at the limit and the others solve for the rest (a few rounds)."""
        dq = np.zeros(7)
        free = np.ones(7, dtype=bool)
        for _ in range(4):
            jf = jac[:, free]
            rest = err - jac[:, ~free] @ dq[~free]
            inv = np.linalg.solve(jf @ jf.T + self.DAMPING**2 * np.eye(6), np.eye(6))
            null = np.eye(int(free.sum())) - jf.T @ inv @ jf
            dq[free] = jf.T @ inv @ rest + null @ (self.NULL_GAIN * (self._q_home - q)[free])
            low, high = q + dq < self._q_low, q + dq > self._q_high
            if not (low | high).any():
                break
            dq = np.clip(q + dq, self._q_low, self._q_high) - q
            free &= ~(low | high)
            if not free.any():
                break
        return np.clip(q + dq, self._q_low, self._q_high) - q

    def _command(self) -> Target:
        raise NotImplementedError
