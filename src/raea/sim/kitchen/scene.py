"""The seeded scene placement (:class:`Layout`, :func:`draw_layout`) and the free cameras."""

from __future__ import annotations

from typing import Any

import numpy as np

from raea.sim.base import SimError
from raea.sim.kitchen.tasks import CAMERA_POSES, LAYOUT_CENTRES, LAYOUT_NAMES, LAYOUT_RANGES, check_task
from raea.sim.mujoco_render import mujoco

_BODIES = ("desk", "slidecabinet", "hingecabinet", "microwave", "lightswitchbaseroot", "knob 2")
"""The bodies a layout moves: the whole kitchen (``desk``) and each task's appliance."""


class Layout:
    """Applies a layout vector (:data:`LAYOUT_NAMES`) to a model, from the model's default placement."""

    def __init__(self, model: Any) -> None:
        self.model = model
        bid = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in _BODIES}
        missing = [n for n, i in bid.items() if i < 0]
        if missing:
            raise SimError(
                f"the Franka Kitchen model has no bodies {missing}; is gymnasium-robotics 1.4.2 installed?"
            )
        self.bid = bid
        self.pos0 = {n: model.body_pos[i].copy() for n, i in bid.items()}
        self.quat0 = {n: model.body_quat[i].copy() for n, i in bid.items()}
        self.current = np.zeros(len(LAYOUT_NAMES))

    def apply(self, layout: np.ndarray) -> None:
        """Moves the bodies to the default placement plus ``layout``'s offsets."""
        v = dict(zip(LAYOUT_NAMES, np.asarray(layout, dtype=np.float64), strict=True))
        m, b = self.model, self.bid
        for name in b:
            m.body_pos[b[name]] = self.pos0[name]
            m.body_quat[b[name]] = self.quat0[name]
        m.body_pos[b["desk"]] += (v["kitchen_dx"], v["kitchen_dy"], 0.0)
        m.body_pos[b["slidecabinet"]] += (v["slide_cabinet_dx"], 0.0, v["slide_cabinet_dz"])
        m.body_pos[b["hingecabinet"]] += (v["hinge_cabinet_dx"], 0.0, v["hinge_cabinet_dz"])
        m.body_pos[b["microwave"]] += (v["microwave_dx"], v["microwave_dy"], 0.0)
        yaw = np.array([np.cos(v["microwave_dyaw"] / 2), 0.0, 0.0, np.sin(v["microwave_dyaw"] / 2)])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, self.quat0["microwave"], yaw)
        m.body_quat[b["microwave"]] = quat
        m.body_pos[b["lightswitchbaseroot"]] += (v["light_switch_dx"], 0.0, v["light_switch_dz"])
        m.body_pos[b["knob 2"]] += (v["knob_dx"], 0.0, v["knob_dz"])
        self.current = np.asarray(layout, dtype=np.float64).copy()


def draw_layout(task: str, rng: np.random.Generator) -> np.ndarray:
    """A layout vector for ``task``: the kitchen shift and the task's appliance offsets, else zeros
    (uniform within :data:`LAYOUT_RANGES` of :data:`LAYOUT_CENTRES`).

    Every task draws the same number of values in the same order, so a seed gives the same kitchen shift
    for every task. Values are rounded to float32 so that the state reproduces them exactly.
    """
    u = rng.uniform(-1.0, 1.0, size=len(LAYOUT_NAMES))
    ranges = {**LAYOUT_RANGES["all"], **LAYOUT_RANGES[check_task(task)]}
    centres = LAYOUT_CENTRES.get(task, {})
    scale = np.array([ranges.get(n, 0.0) for n in LAYOUT_NAMES])
    centre = np.array([centres.get(n, 0.0) for n in LAYOUT_NAMES])
    return (centre + u * scale + 0.0).astype(np.float32).astype(np.float64)  # + 0.0: no -0.0 in the state


def free_camera(name: str) -> Any:
    """The ``mjvCamera`` of :data:`CAMERA_POSES` ``[name]``."""
    pose = CAMERA_POSES[name]
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = pose["lookat"]
    cam.distance = float(pose["distance"])
    cam.azimuth = float(pose["azimuth"])
    cam.elevation = float(pose["elevation"])
    return cam
