"""The scripted experts of the five kitchen tasks (:func:`make_expert`): phase machines whose waypoints
are relative to the (randomised) handles, on top of :class:`~raea.sim.kitchen.ik.KitchenExpert`'s IK."""

from __future__ import annotations

from typing import Any

import numpy as np

from raea.sim.kitchen.ik import CLOSE, OPEN, UP, KitchenExpert, Target, frame, rot_axis, rot_z
from raea.sim.kitchen.tasks import check_task


class _HandleExpert(KitchenExpert):
    """Grasp a vertical handle bar and drag it: pre-grasp in front, onto the bar, close, drag along the
    appliance's motion (tracking its joint, a little ahead), let go, back off."""

    PRE = 0.12  # pre-grasp distance in front of the handle (m)
    DEPTH = -0.005  # site offset along the approach from the bar's axis at the grasp (m)
    WEIGHTS = (0.2, 0.6, 1.0)  # yaw about the bar nearly free, the fingers kept horizontal
    DRAG_STEPS = 90

    def _grasp(self, progress: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The site pose on the handle with the appliance at ``progress`` (None: where it is now)."""
        raise NotImplementedError

    def _progress(self) -> float:
        raise NotImplementedError

    def _drag_goal(self) -> tuple[float, bool]:
        """The progress to drag towards now, and whether the drag is done."""
        raise NotImplementedError

    def _command(self) -> Target:
        pos, mat = self._grasp()
        approach = mat[:, 2]
        w = self.WEIGHTS
        if self.phase == 0:  # in front of the handle, fingers open
            t = Target(pos - self.PRE * approach, mat, OPEN, w)
            if self._reached(t, tol=0.02, rot_tol=0.15) or self.phase_steps >= 60:
                self._advance()
            return t
        if self.phase == 1:  # onto the bar
            t = Target(pos, mat, OPEN, w)
            if self._reached(t, tol=0.01, rot_tol=0.1) or self.phase_steps >= 25:
                self._advance()
            return t
        if self.phase == 2:  # close the fingers on it
            if self.phase_steps >= 5:
                self._advance()
            return Target(pos, mat, CLOSE, w)
        if self.phase == 3:  # drag
            goal, done = self._drag_goal()
            if done or self.phase_steps >= self.DRAG_STEPS:
                self._advance()
            p, r = self._grasp(goal)
            return Target(p, r, CLOSE, w)
        if self.phase == 4:  # let go
            if self.phase_steps >= 4:
                self._advance()
            return Target(self.ee_pos, self.ee_mat, OPEN, w)
        if "rest" not in self.memo:
            self.memo["rest"] = (self.ee_pos - 0.1 * self.ee_mat[:, 2], self.ee_mat)
        p, r = self.memo["rest"]
        return Target(p, r, OPEN, w)


class SlideCabinetExpert(_HandleExpert):
    """Grasp the sliding door's handle and pull it to the right."""

    OPEN_TO = 0.22  # success needs 0.07 (goal 0.37 +- 0.3)

    def _progress(self) -> float:
        return self.joint("slide_cabinet")

    def _grasp(self, progress: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        handle = self.site("slide_site")
        if progress is not None:
            handle[0] += progress - self._progress()
        approach = np.array([0.0, 1.0, 0.0])
        return handle + self.DEPTH * approach, frame(approach, np.array([1.0, 0.0, 0.0]))

    def _drag_goal(self) -> tuple[float, bool]:
        now = self._progress()
        return min(now + 0.08, self.OPEN_TO), now >= self.OPEN_TO - 0.02


class _HingedDoorExpert(_HandleExpert):
    """Grasp a hinged door's handle and swing it about the hinge; the gripper turns with the door by a
    fraction ``YAW_FOLLOW`` of its angle (the bar is round), so the fingers push the bar sideways more
    and more as the door opens instead of relying on friction."""

    JOINT = ""
    HINGE_BODY = ""
    HANDLE_SITE = ""
    SIGN = 1.0  # the direction of opening
    OPEN_TO = 1.0
    LEAD = 0.15  # radians ahead of the door
    YAW0 = 0.0  # gripper yaw at the grasp relative to the closed door's normal
    YAW_FOLLOW = 0.5
    PITCH = 0.0  # approach tilted down from the door's normal by this much (radians)
    GRASP_DZ = 0.0  # grasp the bar this far above its middle (m)

    def _progress(self) -> float:
        return self.SIGN * self.joint(self.JOINT)

    def _grasp(self, progress: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        hinge = self.body_pos(self.HINGE_BODY)
        now = self._progress()
        handle = self.site(self.HANDLE_SITE) + self.GRASP_DZ * UP
        if progress is not None:
            handle = hinge + rot_z(self.SIGN * (progress - now)) @ (handle - hinge)
        else:
            progress = now
        closed = rot_z(-self.SIGN * now) @ self.body_mat(self.HINGE_BODY)  # the door's frame when closed
        yaw = rot_z(self.SIGN * (self.YAW0 + self.YAW_FOLLOW * progress))
        normal, fingers = yaw @ closed[:, 1], yaw @ closed[:, 0]
        approach = np.cos(self.PITCH) * normal - np.sin(self.PITCH) * UP
        return handle + self.DEPTH * approach, frame(approach, fingers)

    def _drag_goal(self) -> tuple[float, bool]:
        now = self._progress()
        return min(now + self.LEAD, self.OPEN_TO), now >= self.OPEN_TO - 0.05


class LeftHingeDoorExpert(_HingedDoorExpert):
    """Open the wall cabinet's left door (R3M's ``ldoor``: joint ``left_hinge_cabinet``, hinged on the
    door's left edge, opening outwards to -1.25 rad; success from -0.95).

    The handle is at the edge of the arm's reach (see ``LAYOUT_CENTRES``) and, as the door swings open,
    moves beyond it, so the expert pinches the lowest graspable part of the bar between its fingertips,
    approaching along the reach, and pulls until the door stalls (typically at -0.85..-0.9 rad) or reaches
    ``PULL_TO``; then it lets go and, unless the door is open past ``PULLED``, goes round the door's free
    edge and swings it on to ``PUSH_TO`` by pushing its inside near that edge with the closed fingers.
    """

    JOINT = "left_hinge_cabinet"
    HINGE_BODY = "hingeleftdoor"
    HANDLE_SITE = "hinge_site1"
    SIGN = -1.0
    LIN_STEP = 0.05  # a longer way than the other tasks': faster steps ...
    GAIN = 1.7  # ... and a firmer lead of the position servos
    PRE = 0.08
    LEAD = 0.2
    DEPTH = -0.04  # the bar between the fingertips' pads, which reaches further
    GRASP_DZ = -0.075  # just above the bar's lower stand-off, the lowest (nearest) part one can grasp
    YAW0 = -0.5  # the approach turned towards the arm's base ...
    PITCH = -0.4  # ... and up from below: along the reach, which is longest that way
    YAW_FOLLOW = 0.0
    PULL_TO = 1.2
    PUSH_FROM = 0.5  # the pull gives way to the push when it stalls past this opening ...
    PULLED = 1.0  # ... and the push is skipped when the pull reached this
    PUSH_TO = 1.15
    PUSH_LEAD = 0.15  # radians ahead of the door
    AROUND = (0.53, 0.06)
    """Door-frame waypoint (x along the door from the hinge, y out of its inside) beyond the door's free
    edge (x = 0.377), on its inside: the way from the handle round the edge."""
    PUSH = (0.36, 0.04)  # the site while pushing: 2 cm in from the free edge, the finger on the inside
    PUSH_DZ = 0.06  # pushing this far above the door's lower edge (m)
    PUSH_YAW = -0.2  # the fingers point along the door towards its hinge, turned this much out of it ...
    PUSH_PITCH = 0.4  # ... and up: nearly as they held the bar
    WEIGHTS_PUSH = (0.3, 0.5, 0.5)

    def _drag_goal(self) -> tuple[float, bool]:
        now = self._progress()
        seen = self.memo.setdefault("pulled", [])
        seen.append(now)
        stalled = len(seen) > 6 and now > self.PUSH_FROM and now - seen[-7] < 0.015
        return min(now + self.LEAD, self.PULL_TO), stalled or now >= self.PULL_TO - 0.05

    def _command(self) -> Target:
        if self.phase <= 4:  # pre-grasp, onto the bar, close, pull, let go
            return super()._command()
        return self._push_command()

    def _door_pose(self, x: float, y: float, progress: float) -> tuple[np.ndarray, np.ndarray]:
        """The site pose at door-frame point (x, y) for pushing, with the door at ``progress``."""
        hinge = self.body_pos(self.HINGE_BODY)
        door = rot_z(self.SIGN * (progress - self._progress())) @ self.body_mat(self.HINGE_BODY)
        pos = hinge + door[:, 0] * x + door[:, 1] * y + (self.PUSH_DZ - 0.2) * UP
        along = -np.cos(self.PUSH_YAW) * door[:, 0] - np.sin(self.PUSH_YAW) * door[:, 1]
        approach = np.cos(self.PUSH_PITCH) * along + np.sin(self.PUSH_PITCH) * UP
        return pos, frame(approach, np.cross(UP, approach))

    def _push_command(self) -> Target:
        now, w = self._progress(), self.WEIGHTS_PUSH
        if self.phase == 5:  # off the bar, the fingers open
            if "off" not in self.memo:
                self.memo["off"] = self.ee_pos - 0.08 * self.ee_mat[:, 2], self.ee_mat
            pos, mat = self.memo["off"]
            t = Target(pos, mat, OPEN, self.WEIGHTS)
            if self._reached(t, tol=0.03, rot_tol=0.2) or self.phase_steps >= 8:
                self._advance()
                if now >= self.PULLED:  # open enough: no push
                    self.phase, self.memo["rest"] = 8, (pos, mat, OPEN)
            return t
        if self.phase == 6:  # round the free edge to the inside of the door
            t = Target(*self._door_pose(*self.AROUND, now), CLOSE, w)
            if self._reached(t, tol=0.03, rot_tol=0.3) or self.phase_steps >= 25:
                self._advance()
            return t
        if self.phase == 7:  # push the inside of the door: it swings open
            if now >= self.PUSH_TO - 0.03 or self.phase_steps >= 60:
                self._advance()
            pos, mat = self._door_pose(*self.PUSH, min(now + self.PUSH_LEAD, self.PUSH_TO))
            return Target(pos, mat, CLOSE, w)
        if "rest" not in self.memo:
            self.memo["rest"] = self.ee_pos - 0.1 * self.ee_mat[:, 2], self.ee_mat, CLOSE
        pos, mat, grip = self.memo["rest"]
        return Target(pos, mat, grip, w)


class MicrowaveExpert(_HingedDoorExpert):
    """Pull the microwave's door open by its handle."""

    JOINT = "microwave"
    HINGE_BODY = "microdoorroot"
    HANDLE_SITE = "microhandle_site"
    SIGN = -1.0
    PITCH = 0.6  # the handle is low and far to the left: reach it from above ...
    YAW0 = 0.15  # ... a little from the right of its normal, which keeps the wrist off the kettle ...
    GRASP_DZ = 0.06  # ... and high on the bar, which the outstretched arm reaches more easily
    YAW_FOLLOW = 0.25
    OPEN_TO = 0.65  # success needs 0.45 (goal 0.75 +- 0.3); the arm reaches ~0.75


class LightSwitchExpert(KitchenExpert):
    """Push the light switch's lever to the left with the side of the closed fingers, near its tip (the
    stove knobs below stick out as far as the lever does)."""

    WEIGHTS = (0.3, 0.3, 1.0)
    START = (0.04, -0.04, 0.005)  # from the lever's tip: right of it, pads over its front 3 cm
    END = (-0.09, -0.04, 0.005)
    TURN_TO = -0.6  # success needs -0.39 (goal -0.69 +- 0.3, the light's joint follows)

    def _command(self) -> Target:
        mat = frame(np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
        if "tip" not in self.memo:
            self.memo["tip"] = self.site("light_site")
        tip = self.memo["tip"]
        start = tip + np.array(self.START)
        w = self.WEIGHTS
        if self.phase == 0:  # to the right of the lever, in front of the hood
            t = Target(start + np.array([0.0, -0.1, 0.0]), mat, CLOSE, w)
            if self._reached(t, tol=0.02, rot_tol=0.15) or self.phase_steps >= 60:
                self._advance()
            return t
        if self.phase == 1:
            t = Target(start, mat, CLOSE, w)
            if self._reached(t, tol=0.01) or self.phase_steps >= 25:
                self._advance()
            return t
        if self.phase == 2:  # sweep left
            if self.joint("light_switch") <= self.TURN_TO or self.phase_steps >= 60:
                self._advance()
            return Target(tip + np.array(self.END), mat, CLOSE, w)
        return Target(tip + np.array([-0.05, -0.15, 0.0]), mat, CLOSE, w)


class BottomBurnerExpert(KitchenExpert):
    """Pinch the bottom-left stove knob's bar from above-right and turn it (gymnasium-robotics'
    ``bottom burner``): the gripper swings about the knob's axis, holding the bar."""

    DEPTH = -0.035  # site offset along the approach from the bar's centre (m)
    PITCH = 0.75  # approach tilted down from the knob's axis: straight in, the wrist runs out of range
    YAW = 0.2  # ... and from the right, which keeps the wrist off the light switch's lever
    TURN_TO = -0.9  # success needs -0.58..-1.18 (goal -0.88 +- 0.3)
    LEAD = 0.25
    WEIGHTS = (1.0, 1.0, 1.0)

    def _command(self) -> Target:
        knob = self.site("knob2_site")
        dial = self.body_mat("knob 2")  # turns with the knob; z is the joint axis, out of the panel
        axis, angle = dial[:, 2], self.joint("knob_Joint_2")
        unturn = rot_axis(axis, -angle)  # the knob's frame at angle 0
        normal, fingers = rot_z(self.YAW) @ (unturn @ -axis), rot_z(self.YAW) @ (unturn @ dial[:, 0])
        approach = np.cos(self.PITCH) * normal - np.sin(self.PITCH) * UP
        offset, pinch0 = self.DEPTH * approach, frame(approach, fingers)

        def at(a: float) -> tuple[np.ndarray, np.ndarray]:
            turn = rot_axis(axis, a)
            return knob + turn @ offset, turn @ pinch0

        w = self.WEIGHTS
        pos, mat = at(angle)
        if self.phase == 0:
            t = Target(pos - 0.1 * mat[:, 2], mat, OPEN, w)
            if self._reached(t, tol=0.02, rot_tol=0.15) or self.phase_steps >= 60:
                self._advance()
            return t
        if self.phase == 1:
            t = Target(pos, mat, OPEN, w)
            if self._reached(t, tol=0.015) or self.phase_steps >= 20:
                self._advance()
            return t
        if self.phase == 2:
            if self.phase_steps >= 5:
                self._advance()
            return Target(pos, mat, CLOSE, w)
        if self.phase == 3:
            if angle <= self.TURN_TO + 0.03 or self.phase_steps >= 60:
                self._advance()
            return Target(*at(max(angle - self.LEAD, self.TURN_TO)), CLOSE, w)
        if self.phase == 4:
            if self.phase_steps >= 4:
                self._advance()
            return Target(pos, mat, OPEN, w)
        return Target(pos - 0.12 * mat[:, 2], mat, OPEN, w)


_EXPERTS: dict[str, type[KitchenExpert]] = {
    "slide-cabinet": SlideCabinetExpert,
    "left-hinge-door": LeftHingeDoorExpert,
    "microwave": MicrowaveExpert,
    "light-switch": LightSwitchExpert,
    "bottom-burner": BottomBurnerExpert,
}


def make_expert(task: str, model: Any = None) -> KitchenExpert:
    """The scripted expert of ``task`` (``model``: a default-placement kitchen model to use, optional)."""
    return _EXPERTS[check_task(task)](task, model)
