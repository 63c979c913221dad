"""``raea serve``: an asyncio websocket policy server that openpi-client drives unchanged.

The protocol is openpi's (``openpi_client.websocket_client_policy``):

1. On connect the server sends one binary frame, the policy's metadata as msgpack
   (:meth:`raea.serve.session.ServedPolicy.metadata`).
2. Each request is a binary msgpack map of observation keys, arrays in openpi's msgpack-numpy scheme
   (:mod:`raea.serve.wire`).
3. The reply is a binary msgpack map holding ``"actions"`` ``(n, action_dim)`` float32 in the robot's
   units, ``"server_timing"`` (ms), the session's ``"episode"`` bookkeeping, and the request's
   ``"request_id"`` when it had one.
4. A failed request is answered with a text frame carrying the error; the session, the server and the
   other sessions go on. So is a message over the size limit, up to :data:`OVERSIZE_READ_FACTOR` times
   it; a bigger one is not read at all and closes its connection (websocket close code 1009, "message
   too big"), so that no client can make the server buffer more than that.

HTTP GET ``/healthz`` on the same port answers 200 ``ok``. With an API key set, a connection without the
header ``Authorization: Api-Key KEY`` (what openpi-client sends for ``api_key=KEY``) or ``Api-Key: KEY``
is refused with HTTP 401 (``/healthz`` stays open). Inference runs on a pool of ``workers`` threads
(default one); a session's requests are answered one after another (a connection reads its next
message only after replying), while different sessions may run at once on different workers over the
shared network, encoders and memory bank, whose compute (onnxruntime, FAISS, PyTorch) releases the GIL.
The event loop keeps reading, answering pings and health checks meanwhile.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from raea.errors import UserError
from raea.serve import wire
from raea.serve.session import REQUEST_ID, ServedPolicy, Session

log = logging.getLogger("raea.serve")

DEFAULT_MAX_MESSAGE_BYTES = 8 << 20
"""Default request size limit (8 MiB: three 720p uint8 images fit)."""

MAX_MESSAGE_BYTES_LIMIT = 256 << 20
"""Largest request size limit ``--max-message-mb`` may set."""

OVERSIZE_READ_FACTOR = 4
"""Messages up to this many times the size limit are read and refused with a text frame (the session
goes on); bigger ones close their connection unread (code 1009)."""

MAX_WORKERS = 16
"""Most inference threads ``workers`` may ask for."""

HEALTH_PATH = "/healthz"


def authorised(headers: Headers, api_key: str) -> bool:
    """Whether ``headers`` carry ``api_key`` as ``Authorization: Api-Key KEY`` or ``Api-Key: KEY``."""
    given = [
        v.removeprefix("Api-Key ").strip()
        for v in headers.get_all("Authorization")
        if v.startswith("Api-Key ")
    ]
    given += [v.strip() for v in headers.get_all("Api-Key")]
    want = api_key.encode()
    return any(hmac.compare_digest(g.encode(), want) for g in given)


class PolicyServer:
    """The websocket server of one :class:`~raea.serve.session.ServedPolicy`.

    Args:
        served: the policy and its key map.
        api_key: refuse connections without it (``None``: open).
        max_message_bytes: the request size limit (1 byte .. :data:`MAX_MESSAGE_BYTES_LIMIT`).
        workers: inference threads (1 .. :data:`MAX_WORKERS`): more answer more sessions at once on a
            machine with the cores for them.
    """

    def __init__(
        self,
        served: ServedPolicy,
        api_key: str | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        workers: int = 1,
    ) -> None:
        if not 1 <= max_message_bytes <= MAX_MESSAGE_BYTES_LIMIT:
            raise UserError(
                f"the message size limit must be in 1..{MAX_MESSAGE_BYTES_LIMIT} bytes, got {max_message_bytes}"
            )
        if not 1 <= workers <= MAX_WORKERS:
            raise UserError(f"the inference workers must be in 1..{MAX_WORKERS}, got {workers}")
        if api_key is not None and not api_key.strip():
            raise UserError("the API key must not be empty")
        self.served, self.api_key, self.max_message_bytes = served, api_key, max_message_bytes
        self._metadata = wire.pack(served.metadata())
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="raea-infer")
        self.sessions = 0  # open connections

    def start(self, host: str, port: int) -> Any:
        """The ``websockets`` server coroutine (await it inside a running loop)."""
        return serve(
            self._handle,
            host,
            port,
            process_request=self._process_request,
            compression=None,
            max_size=self.max_message_bytes * OVERSIZE_READ_FACTOR,
            server_header="raea-serve",
        )

    async def run(self, host: str, port: int, stop: asyncio.Future | None = None) -> None:
        """Serves until ``stop`` resolves (forever when ``None``)."""
        async with self.start(host, port) as server:
            for sock in server.sockets:
                log.info("serving on ws://%s:%s", *sock.getsockname()[:2])
            await (stop if stop is not None else asyncio.get_running_loop().create_future())

    def close(self) -> None:
        """Stops the inference thread (after the request it is running)."""
        self._pool.shutdown(wait=True)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?", 1)[0] == HEALTH_PATH:
            return connection.respond(HTTPStatus.OK, "ok\n")
        if self.api_key is not None and not authorised(request.headers, self.api_key):
            log.warning("refused %s: missing or wrong API key", connection.remote_address)
            return connection.respond(
                HTTPStatus.UNAUTHORIZED,
                "missing or wrong API key: send the header 'Authorization: Api-Key KEY'\n",
            )
        return None

    async def _handle(self, ws: ServerConnection) -> None:
        peer = ws.remote_address
        session = self.served.new_session()
        self.sessions += 1
        log.info("session opened: %s (%d open)", peer, self.sessions)
        try:
            await ws.send(self._metadata)
            async for message in ws:
                await ws.send(await self._answer(session, message))
        except ConnectionClosed as e:
            log.info("session %s closed: %s", peer, e)
        finally:
            self.sessions -= 1
            log.info("session closed: %s (%d open)", peer, self.sessions)

    async def _answer(self, session: Session, message: str | bytes) -> str | bytes:
        """The reply to one message: msgpack bytes, or a text frame naming the error."""
        received = time.perf_counter()
        if isinstance(message, str):
            return "raea serve: error: requests must be binary msgpack frames, got a text frame"
        try:
            request = wire.unpack(message, self.max_message_bytes)
            loop = asyncio.get_running_loop()
            reply = await loop.run_in_executor(self._pool, session.infer, request)
        except UserError as e:
            return f"raea serve: error: {e}"
        except Exception as e:  # a bug: report it, keep serving
            log.exception("internal error answering %s", getattr(session, "instruction", None))
            return f"raea serve: internal error: {type(e).__name__}: {e}"
        out: dict[str, Any] = {
            "actions": reply.actions,
            "server_timing": {
                "infer_ms": reply.infer_ms,
                "total_ms": (time.perf_counter() - received) * 1e3,
            },
            "episode": {"index": reply.episode, "new": reply.new_episode, "step": reply.step},
        }
        rid = request.get(REQUEST_ID) if isinstance(request, dict) else None
        if isinstance(rid, str | int):
            out[REQUEST_ID] = rid
        return wire.pack(out)


class ServerThread:
    """A :class:`PolicyServer` on its own event loop in a background thread (tests, benchmarks, notebooks).

    ``port=0`` picks a free port (:attr:`port` after :meth:`start`). Use as a context manager.
    """

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0) -> None:
        self.server, self.host, self.port = server, host, port
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="raea-serve", daemon=True)
        self._stop: asyncio.Future | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> ServerThread:
        self._thread.start()
        self._ready.wait(timeout=60)
        if self._error is not None:
            raise self._error
        return self

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as e:  # handed to start()
            self._error = e
            self._ready.set()

    async def _main(self) -> None:
        self._stop = self._loop.create_future()
        ws_server: Server
        async with self.server.start(self.host, self.port) as ws_server:
            self.port = int(ws_server.sockets[0].getsockname()[1])
            self._ready.set()
            await self._stop

    def stop(self) -> None:
        if self._stop is not None and not self._stop.done():
            self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(timeout=30)
        self.server.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
