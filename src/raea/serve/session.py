"""A served policy and its sessions: one independent episode state per connection (paper §3.2).

:class:`ServedPolicy` wraps a loaded :class:`~raea.policy.policy.RAEAPolicy` (RAEA, or its retrieval-off
BC network) with the key map it is fed through and the metadata a client receives on connect.
:meth:`ServedPolicy.new_session` gives a :class:`Session` per connection: its own action queue, query
state and episode (``RAEAPolicy.new_session``, which shares the loaded network, encoders and memory bank).

A session's first request, and any request whose instruction differs from the one before, starts a new
episode (``reset``): the memory is queried with instruction + observation. Later requests query with the
observation only, as in the evaluation harness, because they go through the same ``select_action``. Each
request returns the actions the policy would execute before it reads the next observation (its
``n_action_steps``), in the robot's units.

A session is not thread-safe: its requests must come one after another (the server answers a
connection's request before reading its next). Different sessions may run at once on different threads.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raea.errors import UserError
from raea.serve.keymap import KeyMap, default_keymap

REQUEST_ID = "request_id"
"""A request's optional key whose value (a string or an integer) the reply echoes."""


@dataclass(frozen=True)
class Reply:
    """One answered request: the actions ``(n, action_dim)`` float32 and the session's bookkeeping."""

    actions: np.ndarray
    new_episode: bool
    episode: int
    step: int
    infer_ms: float


class Session:
    """One connection's episode state over a shared policy (see the module docstring)."""

    def __init__(self, served: ServedPolicy) -> None:
        self.served = served
        self.policy = served.policy.new_session()
        self.instruction: str | None = None
        self.episode = 0
        self.step = 0  # actions returned in this episode

    def infer(self, request: Any) -> Reply:
        """Actions for a decoded request.

        Raises:
            RequestError: the request does not fit the run (missing key, shape, dtype, NaN...).
            UserError: the policy refuses the observation (e.g. no task for a task-scoped run).
        """
        s = self.served
        obs, instruction = s.keymap.observation(request, s.image_hw, s.proprio_dim)
        start = time.perf_counter()
        new = instruction != self.instruction
        if new:  # a new episode: fresh queue and query state; the first query uses the instruction
            self.policy.reset()
            self.instruction, self.episode, self.step = instruction, self.episode + 1, 0
        try:
            actions = [self.policy.select_action(obs)]
            while not self.policy.needs_observation():  # the rest of the chunk it would execute
                actions.append(self.policy.select_action(obs))
        except BaseException:
            self.instruction = None  # a failed step leaves no half-played chunk: the next request starts anew
            raise
        out = np.stack(actions).astype(np.float32)
        self.policy.retrieved_tasks.clear()  # kept for evaluation's retrieval precision; unbounded here
        self.policy.retrieved_robots.clear()
        self.step += len(out)
        return Reply(out, new, self.episode, self.step, (time.perf_counter() - start) * 1e3)


class ServedPolicy:
    """A loaded RAEA policy, the key map that feeds it and its metadata.

    Args:
        policy: a :class:`~raea.policy.policy.RAEAPolicy` (anything with ``new_session``, ``reset``,
            ``select_action`` and ``needs_observation`` and its attributes).
        keymap: request keys -> the run's inputs (default: :func:`~raea.serve.keymap.default_keymap`).
        run_dir: the run folder (for the metadata).

    Raises:
        UserError: the key map does not feed the policy's cameras, or a task-scoped run has no task key.
    """

    def __init__(self, policy: Any, keymap: KeyMap | None = None, run_dir: str | Path | None = None) -> None:
        if not hasattr(policy, "new_session"):
            raise UserError(
                f"raea serve serves RAEA runs (retrieval on or off); this run's policy is a "
                f"{type(policy).__name__}, which has no per-session state to give each connection"
            )
        scope = getattr(getattr(policy, "scope", None), "mode", "all")
        keymap = keymap or default_keymap(policy.cameras, task=scope == "task")
        fed = [cam for _, cam in keymap.cameras]
        if fed != list(policy.cameras):
            raise UserError(f"the key map feeds cameras {fed}, the policy reads {list(policy.cameras)}")
        if scope == "task" and keymap.task is None:
            raise UserError(
                "the run retrieves from the observed task's memory only (retrieval scope 'task'), so the key "
                "map needs a 'task' key; or serve with --scope instruction (the task inferred from the "
                "instruction) or --scope all"
            )
        self.policy, self.keymap = policy, keymap
        self.run_dir = None if run_dir is None else str(run_dir)
        hw = policy.image_hw or (policy.run.image_size, policy.run.image_size)
        self.image_hw: tuple[int, int] = (int(hw[0]), int(hw[1]))
        self.proprio_dim = int(policy.embodiment.proprio_dim)
        self.scope = scope

    def warm_up(self) -> float:
        """Answers one synthetic request (grey images, zero proprio) on a throw-away session, so that the
        encoders and the bank are loaded before the first client's request; returns its milliseconds."""
        h, w = self.image_hw
        request: dict[str, Any] = {key: np.full((h, w, 3), 128, np.uint8) for key, _ in self.keymap.cameras}
        request[self.keymap.proprio] = np.zeros(self.proprio_dim, np.float32)
        request[self.keymap.instruction] = "warm up"
        if self.keymap.task is not None:
            train_tasks = list(self.policy.run.train_tasks)
            if not train_tasks:
                return 0.0  # a task-scoped run without its task list: warmed by the first request
            request[self.keymap.task] = train_tasks[0]
        start = time.perf_counter()
        self.new_session().infer(request)
        return (time.perf_counter() - start) * 1e3

    def new_session(self) -> Session:
        """A fresh session (new episode state, shared network and memory)."""
        return Session(self)

    def metadata(self) -> dict[str, Any]:
        """What the server sends on connect: the policy, embodiment, action and chunk sizes, the cameras
        and image size it expects, its request keys and its instruction handling."""
        p, c = self.policy, self.policy.config
        emb = p.embodiment
        h, w = self.image_hw
        return {
            "server": "raea",
            "policy": {
                "run": self.run_dir,
                "kind": p.run.policy_type,
                "method": p.run.method,
                "suite": p.run.suite,
                "train_tasks": list(p.run.train_tasks),
                "retrieval": bool(c.retrieval),
                "k": int(c.k),
                "retrieval_scope": self.scope,
            },
            "embodiment": {
                "name": emb.name,
                "action_names": list(emb.action_names),
                "proprio_names": list(emb.proprio_names),
            },
            "action_dim": int(emb.action_dim),
            "proprio_dim": self.proprio_dim,
            "chunk_length": int(c.chunk),
            "action_horizon": int(p.n_action_steps),
            "cameras": [
                {"key": key, "camera": cam, "height": h, "width": w, "channels": 3, "dtype": "uint8"}
                for key, cam in self.keymap.cameras
            ],
            "image_size": [h, w],
            "image_resize": "PIL bilinear to image_size (as training's frames were rendered)",
            "keys": self.keymap.to_json(),
            "instruction": {
                "key": self.keymap.instruction,
                "used": True,
                "modality": p.instruction_mode,
                "query": p.query_mode,
                "new_episode_on_change": True,
                "first_query": "instruction + observation" if p.query_mode == "both" else p.query_mode,
                "later_queries": "observation" if p.query_mode == "both" else p.query_mode,
            },
            "reply": {
                "actions": f"(action_horizon, action_dim) float32, raw {emb.name} units",
                "echo": REQUEST_ID,
            },
        }
