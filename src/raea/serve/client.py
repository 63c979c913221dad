"""A whole robot loop without a robot: a simulator episode driven through a policy server.

:func:`drive_episode` plays the robot's part with openpi-client's ``WebsocketClientPolicy``: it renders
the simulator's cameras, sends them under the request keys the server's metadata names, executes every
action of each reply's chunk, and asks again. It never loads the policy itself, so it exercises exactly
the path a real robot's computer would (wire format, key map, sessions, chunking).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from raea.errors import UserError
from raea.eval.video import tile_cameras


@dataclass(frozen=True)
class ClientEpisode:
    """One episode driven through the server."""

    success: bool
    steps: int
    requests: int
    latencies_ms: tuple[float, ...]
    frames: list[np.ndarray] | None


def request_for(obs: dict[str, Any], metadata: dict[str, Any], instruction: str, task: str) -> dict[str, Any]:
    """A simulator observation as the server's request: each camera under its request key."""
    keys = metadata["keys"]
    out: dict[str, Any] = {cam["key"]: obs["images"][cam["camera"]] for cam in metadata["cameras"]}
    out[keys["proprio"]] = np.asarray(obs["proprio"], np.float32)
    out[keys["instruction"]] = instruction
    if keys.get("task"):
        out[keys["task"]] = task
    return out


def drive_episode(
    client: Any,
    env: Any,
    task: str,
    instruction: str,
    env_seed: int,
    max_steps: int,
    video: bool = False,
) -> ClientEpisode:
    """Rolls one episode out in ``env`` with the actions a server sends ``client`` (an openpi client).

    The episode ends at the env's first success or after ``max_steps`` actions.

    Raises:
        UserError: the server answered a request with an error, or sent actions of the wrong size.
    """
    meta = client.get_server_metadata()
    cameras = [c["camera"] for c in meta["cameras"]]
    action_dim = int(meta["action_dim"])
    can_skip_render = not video and hasattr(env, "set_rendering")
    obs = env.reset(seed=env_seed)
    frames: list[np.ndarray] | None = [tile_cameras(obs["images"], cameras)] if video else None
    steps, requests, latencies, success = 0, 0, [], False
    while steps < max_steps and not success:
        start = time.perf_counter()
        try:
            reply = client.infer(request_for(obs, meta, instruction, task))
        except RuntimeError as e:  # openpi-client's way of passing the server's error text on
            raise UserError(f"the server refused a request: {e}") from None
        latencies.append((time.perf_counter() - start) * 1e3)
        requests += 1
        actions = np.asarray(reply["actions"], np.float32)
        if actions.ndim != 2 or actions.shape[1] != action_dim or len(actions) == 0:
            raise UserError(f"the server sent actions of shape {actions.shape}, expected (n, {action_dim})")
        for i, action in enumerate(actions):
            if can_skip_render:  # render only the observation the next request sends
                env.set_rendering(i == len(actions) - 1 or steps + 1 == max_steps)
            obs, _reward, done, _info = env.step(action)
            steps += 1
            if frames is not None:
                frames.append(tile_cameras(obs["images"], cameras))
            if done:
                success = True
                break
            if steps >= max_steps:
                break
    if can_skip_render:
        env.set_rendering(True)
    return ClientEpisode(success, steps, requests, tuple(latencies), frames)
