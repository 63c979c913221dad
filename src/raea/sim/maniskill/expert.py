"""The ManiSkill experts: ManiSkill's own motion-planning solutions, tracked in end-effector deltas.

ManiSkill's solutions (``mani_skill.examples.motionplanning.panda.solutions``, mplib screw and RRT
plans) drive the arm in joint positions (``pd_joint_pos``). raea's ManiSkill suite acts in
``pd_ee_delta_pose``, as the paper's ManiSkill experiments do, so at each reset :class:`PlanExpert` runs
the task's solution in a private, state-only copy of the scene reset from the same seed (the same start),
and records the joint targets the planner commands at each step and the gripper's command. Acting, it
asks for the end-effector pose that the recorded joint target reaches (forward kinematics) from the
pose the arm is at now: the delta, scaled to the controller's limits, is the action. A target farther than
one step's limit is asked for again at the next step, so the arm never falls behind the plan (ManiSkill's
own ``replay_trajectory`` converts joint-position demos to ``pd_ee_delta_pose`` the same way).
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np

from raea.sim.maniskill.tasks import ENV_IDS, MAX_STEPS, SOLUTIONS


class _Recorder:
    """Wraps the planning env: records each step's joint target (all joints) and gripper command."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.targets: list[np.ndarray] = []
        self.grip: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        self.targets.clear()
        self.grip.clear()
        return self.env.reset(*args, **kwargs)

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        ctrl = self.env.unwrapped.agent.controller
        arm = ctrl.controllers["arm"]
        q = ctrl.articulation.get_qpos().clone()
        q[:, arm.active_joint_indices] = arm._target_qpos
        self.targets.append(q.cpu().numpy()[0].astype(np.float64))
        self.grip.append(float(np.asarray(action, dtype=np.float64).reshape(-1)[-1]))
        return out


class PlanExpert:
    """One task's motion-planning expert for a :class:`~raea.sim.maniskill.env.ManiSkillEnv`.

    Args:
        task: a :data:`~raea.sim.maniskill.tasks.TASKS` name.
    """

    def __init__(self, task: str) -> None:
        self.task = task
        self._plan_env: Any = None
        self._targets: np.ndarray | None = None
        self._grip: np.ndarray | None = None
        self._t = 0
        self._pin: Any = None
        self._pin_of: Any = None
        self.planned: bool | None = None
        """Whether the last plan reached the task's success (``None``: not planned since reset)."""

    def reset(self) -> None:
        self._targets = self._grip = None
        self._t, self.planned = 0, None

    def plan(self, seed: int) -> bool:
        """Runs the task's solution from ``reset(seed)``; True when it reached success."""
        import gymnasium as gym
        from mani_skill.examples.motionplanning.panda import solutions

        if self._plan_env is None:
            self._plan_env = gym.make(
                ENV_IDS[self.task],
                obs_mode="none",
                control_mode="pd_joint_pos",
                render_mode=None,
                sim_backend="cpu",
                max_episode_steps=4 * MAX_STEPS,
            )
        rec = _Recorder(self._plan_env)
        with contextlib.redirect_stdout(io.StringIO()):  # the planner prints its failures
            try:
                res = getattr(solutions, SOLUTIONS[self.task])(rec, seed=seed, debug=False, vis=False)
            except Exception:  # noqa: BLE001 - a plan that raises is a failed plan; collection retries
                res = -1
        ok = not isinstance(res, int) and bool(np.asarray(res[-1]["success"]).reshape(-1)[0])
        self.planned = ok and len(rec.targets) > 0
        if self.planned:
            self._targets, self._grip = np.stack(rec.targets), np.asarray(rec.grip)
        return self.planned

    def act(self, env: Any, seed: int) -> np.ndarray:
        """The next 7-d ``pd_ee_delta_pose`` action for ManiSkill env ``env``, reset from ``seed`` (the plan
        is made at the episode's first call)."""
        import sapien
        from mani_skill.trajectory.utils.actions.conversion import delta_pose_to_pd_ee_delta

        u = env.unwrapped
        if self.planned is None:
            self.plan(seed)
        if not self.planned or self._targets is None or self._grip is None:
            return np.zeros(7, np.float32)  # no plan: stand still (the episode fails, collection retries)
        ctrl = u.agent.controller
        arm = ctrl.controllers["arm"]
        if self._pin_of is not u:
            self._pin, self._pin_of = ctrl.articulation.create_pinocchio_model(), u
        t = min(self._t, len(self._targets) - 1)
        self._pin.compute_forward_kinematics(self._targets[t])
        target = ctrl.articulation.pose.sp * self._pin.get_link_pose(arm.ee_link.index)
        ee = arm.ee_link.pose.sp
        delta = sapien.Pose(target.p - ee.p, (ee * target.inv()).q)
        a = np.asarray(delta_pose_to_pd_ee_delta(arm, delta), dtype=np.float64)
        within = np.abs(a[:3]).max() <= 1.0 and np.linalg.norm(a[3:]) <= 1.0
        a[:3] = np.clip(a[:3], -1.0, 1.0)
        a[3:] /= max(float(np.linalg.norm(a[3:])), 1.0)
        if within:
            self._t += 1
        return np.r_[a, self._grip[t]].astype(np.float32)

    def close(self) -> None:
        if self._plan_env is not None:
            self._plan_env.close()
            self._plan_env = None
