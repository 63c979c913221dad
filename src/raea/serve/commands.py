"""``raea serve`` and ``raea client``: a policy server for a robot, and a simulator that plays the robot.

Examples::

    raea serve --policy runs/raea --port 8000 --api-key "$KEY" --keys droid-keys.json
    raea client --suite SUITE --task TASK --server ws://localhost:8000 --video ep.mp4

``raea serve`` loads the run once and serves it over openpi's websocket protocol (:mod:`raea.serve.server`)
until interrupted; ``raea client`` drives simulator episodes through a running server with openpi-client
and prints whether they succeeded.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from raea.errors import UserError

if TYPE_CHECKING:
    from raea.serve.session import ServedPolicy

MAX_EPISODES = 1000


@dataclass(frozen=True)
class ServeCmd:
    """Serve a trained policy to a robot over openpi's websocket protocol.

    Attributes:
        policy: run folder of a RAEA policy (retrieval on or off).
        host: interface to listen on (0.0.0.0: every interface).
        port: TCP port (websocket and HTTP GET /healthz).
        api_key: refuse connections without the header ``Authorization: Api-Key KEY`` (default: open).
        keys: key-map JSON file: robot observation keys -> the run's cameras, proprio and instruction
            (default: the run's camera names, "proprio" and "prompt").
        scope: retrieval scope override: "all", "task" (needs a task key) or "instruction" (the task
            inferred from the instruction); default: the run's.
        max_message_mb: request size limit in MiB (a larger message is refused with a text frame; one
            over 4 times the limit closes its connection unread).
        threads: onnxruntime threads of the image and text encoders: 1 is fastest on cores shared with
            other work; 2 cuts one client's latency on an idle 2-core machine.
        torch_threads: PyTorch intra-op threads of the generator on the CPU: 1 is fastest for the
            default small generators (two threads doubled their time, from thread hand-offs).
        workers: inference threads (1..16): sessions answered at once. More serve more robots on a
            machine with spare cores (workers x threads should not exceed them).
        device: where the policy runs: cpu (default), cuda, cuda:N or auto.
        bank: memory bank to retrieve from instead of the run's bank_path.
    """

    policy: Path
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    keys: Path | None = None
    scope: str | None = None
    max_message_mb: float = 8.0
    threads: int = 1
    torch_threads: int = 1
    workers: int = 1
    device: str = "cpu"
    bank: Path | None = None


def load_served(
    run_dir: str | Path,
    keys: str | Path | None = None,
    scope: str | None = None,
    device: str = "cpu",
    bank: str | Path | None = None,
    encoder: Any | None = None,
    encoder_threads: int | None = None,
) -> ServedPolicy:
    """The :class:`~raea.serve.session.ServedPolicy` of a run folder (loaded with the run's own loader).

    ``encoder`` defaults to the run's frozen encoders; ``encoder_threads`` sets their onnxruntime threads
    (default: theirs, two). One thread is faster on cores shared with other work (27 against 45 ms a
    request measured on 2 busy cores).

    Raises:
        RunError: the run is missing, corrupt or not a RAEA run; UserError: a bad key map.
    """
    from raea.policy.policy import RAEAPolicy
    from raea.run import RunError, check_run, read_run_config
    from raea.serve.keymap import load_keymap
    from raea.serve.session import ServedPolicy

    cfg = read_run_config(run_dir)
    if cfg.policy_type != "raea":
        raise RunError(
            f"raea serve serves RAEA runs (retrieval on or off); {str(run_dir)!r} is a "
            f"{cfg.policy_type!r} run"
        )
    check_run(cfg)
    keymap = None if keys is None else load_keymap(keys, cfg.cameras)
    kwargs: dict[str, Any] = {"device": device}
    if scope is not None:
        kwargs["scope"] = scope
    if bank is not None:
        kwargs["bank"] = bank
    if encoder is None:
        from raea.encoders import encoders_for

        encoder = encoders_for(cfg.get("encoder_identity") or None)
        if encoder_threads is not None:
            _pin_threads(encoder, encoder_threads)
    kwargs["encoder"] = encoder
    policy = RAEAPolicy.from_run(cfg, **kwargs)
    return ServedPolicy(policy, keymap, run_dir)


def _pin_threads(encoder: Any, threads: int) -> None:
    """Sets the intra-op threads of a ``MultiModalEncoder``'s encoders before their first use (they open
    their onnxruntime sessions lazily, with their config's ``threads``)."""
    import dataclasses

    for enc in encoder.encoders.values():
        config = getattr(enc, "config", None)
        if dataclasses.is_dataclass(config) and not isinstance(config, type) and hasattr(config, "threads"):
            enc.config = dataclasses.replace(config, threads=threads)


def run_serve(cmd: ServeCmd) -> int:
    """``raea serve``: load the run, then serve until interrupted."""
    import asyncio

    from raea.device import resolve_device
    from raea.serve.server import MAX_MESSAGE_BYTES_LIMIT, MAX_WORKERS, PolicyServer

    if not 1 <= cmd.port <= 65535:
        raise UserError(f"--port must be in 1..65535, got {cmd.port}")
    limit_mb = MAX_MESSAGE_BYTES_LIMIT >> 20
    if not 0 < cmd.max_message_mb <= limit_mb:
        raise UserError(f"--max-message-mb must be in (0, {limit_mb}], got {cmd.max_message_mb}")
    for name, value in (("--threads", cmd.threads), ("--torch-threads", cmd.torch_threads)):
        if not 1 <= value <= 64:
            raise UserError(f"{name} must be in 1..64, got {value}")
    if not 1 <= cmd.workers <= MAX_WORKERS:
        raise UserError(f"--workers must be in 1..{MAX_WORKERS}, got {cmd.workers}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("raea.serve").setLevel(logging.INFO)
    import torch

    torch.set_num_threads(cmd.torch_threads)
    served = load_served(
        cmd.policy, cmd.keys, cmd.scope, resolve_device(cmd.device), cmd.bank, encoder_threads=cmd.threads
    )
    print(f"raea serve: loaded {cmd.policy}; warm-up request {served.warm_up():.0f} ms", file=sys.stderr)
    torch.set_num_threads(cmd.torch_threads)  # loading an encoder may have set its own thread count
    server = PolicyServer(served, cmd.api_key, int(cmd.max_message_mb * (1 << 20)), workers=cmd.workers)
    print(
        f"raea serve: {cmd.policy} on ws://{cmd.host}:{cmd.port} (health: http://{cmd.host}:{cmd.port}/healthz"
        f"{', API key required' if cmd.api_key else ''})",
        file=sys.stderr,
    )
    try:
        asyncio.run(server.run(cmd.host, cmd.port))
    except KeyboardInterrupt:
        print("raea serve: stopped", file=sys.stderr)
    except OSError as e:  # the port is taken, or the host is not an interface of this machine
        raise UserError(f"cannot listen on {cmd.host}:{cmd.port}: {e.strerror or e}") from None
    finally:
        server.close()
    return 0


@dataclass(frozen=True)
class ClientCmd:
    """Drive simulator episodes through a running policy server (with openpi-client) and record them.

    Attributes:
        task: the simulator task.
        server: the server's websocket URL (ws://HOST:PORT).
        suite: the simulator (a registered suite: metaworld, kitchen).
        episodes: episodes to run.
        video: mp4 path of the first episode (cameras side by side).
        seed: evaluation seed index of the starts (env seed = the suite's eval_env_seed(seed, episode)).
        instruction: the instruction sent (default: the suite's first for the task).
        api_key: sent as ``Authorization: Api-Key KEY``.
        max_steps: step limit per episode (default: the suite's).
    """

    task: str
    server: str = "ws://127.0.0.1:8000"
    suite: str = "metaworld"
    episodes: int = 1
    video: Path | None = None
    seed: int = 0
    instruction: str | None = None
    api_key: str | None = None
    max_steps: int | None = None


def run_client(cmd: ClientCmd) -> int:
    """``raea client``: one line per episode and a summary; exit 0 when every request was answered."""
    from raea.eval.video import write_mp4
    from raea.serve.client import drive_episode
    from raea.sim.base import get_suite

    spec = get_suite(cmd.suite)
    spec.check_task(cmd.task)
    if not 1 <= cmd.episodes <= MAX_EPISODES:
        raise UserError(f"--episodes must be in 1..{MAX_EPISODES}, got {cmd.episodes}")
    max_steps = spec.max_steps if cmd.max_steps is None else cmd.max_steps
    if not 1 <= max_steps <= spec.max_steps:
        raise UserError(f"--max-steps must be in 1..{spec.max_steps}, got {max_steps}")
    if not cmd.server.startswith(("ws://", "wss://")):
        raise UserError(f"--server must be a websocket URL like ws://HOST:PORT, got {cmd.server!r}")
    client = _connect(cmd.server, cmd.api_key)
    meta = client.get_server_metadata()
    cameras = tuple(c["camera"] for c in meta["cameras"])
    h, w = meta["image_size"]
    env = spec.make_env(cmd.task, cameras=cameras, size=int(h))
    instruction = cmd.instruction or spec.instructions(cmd.task)[0]
    wins = 0
    try:
        for i in range(cmd.episodes):
            if i:  # one connection per episode: the server starts a session (an episode) per connection,
                _close(client)  # and openpi-client's reset() sends nothing
                client = _connect(cmd.server, cmd.api_key)
            record = cmd.video is not None and i == 0
            seed = spec.eval_env_seed(cmd.seed, i)
            ep = drive_episode(client, env, cmd.task, instruction, seed, max_steps, video=record)
            wins += ep.success
            lat = sorted(ep.latencies_ms)
            print(
                f"episode {i} (env seed {seed}): {'success' if ep.success else 'failure'} after {ep.steps} "
                f"steps, {ep.requests} requests, request-to-reply p50 {lat[len(lat) // 2]:.1f} ms"
            )
            if record and ep.frames and cmd.video is not None:
                write_mp4(ep.frames, cmd.video, fps=30.0)
                print(f"video: {cmd.video}")
    finally:
        env.close()
        _close(client)
    print(f"{cmd.suite}/{cmd.task}: {wins}/{cmd.episodes} successes through {cmd.server}")
    return 0


def _close(client: Any) -> None:
    """Closes an openpi client's connection (it has no public close; its socket is ``_ws``)."""
    ws = getattr(client, "_ws", None)
    if ws is not None:
        ws.close()


def _connect(url: str, api_key: str | None) -> Any:
    try:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy
    except ImportError as e:
        raise UserError(
            f"raea client needs openpi-client ({e}); run `make install`, or "
            "`pip install --no-deps openpi-client==0.1.2 typing_extensions`"
        ) from None
    try:
        return WebsocketClientPolicy(url, api_key=api_key)
    except OSError as e:
        raise UserError(f"cannot connect to the policy server at {url}: {e}") from None
    except Exception as e:  # websockets' InvalidStatus (e.g. 401 for a wrong API key), InvalidURI, ...
        raise UserError(f"the policy server at {url} refused the connection: {e}") from None
