"""``raea serve`` under load (issue 20): openpi-client on loopback against a server subprocess.

Three phases, each against a fresh ``raea serve --policy RUN`` process (its CPU time read from /proc):

- ``single``: one client, two 128² cameras (the run's), retrieval on: request-to-reply latency (the
  client's ``infer`` call, end to end) at ``--rate`` Hz for ``--single-requests`` requests.
- ``concurrent``: ``--clients`` clients, each a thread with its own connection and instruction, each
  sending at ``--rate`` Hz (a request is sent when the previous reply is in and its slot has come, so a
  slow server lowers the rate rather than queueing without bound) for ``--seconds``. Every request
  carries a request id; a reply with another id, another session's episode, or none at all is counted
  as mixed up or dropped. Reported: achieved rate, latency p50/p99, the server process's CPU use.
- ``--chunked``: clients behave like a robot running openpi's action-chunk loop at ``--rate`` Hz
  control: each reply's ``action_horizon`` actions are played one per control period, and the next
  request is sent when they are done (a request every ``action_horizon / rate`` seconds). A reply that
  comes more than one control period after its slot is *late* (the robot would have held an action
  for a step); reported as ``late_replies`` with the control rate achieved.
- ``--stagger``: each client starts its schedule at a random phase of its period (seeded by its index),
  as independent robots would; without it every client sends in the same slots (the worst case).
- ``--workers``: the server's inference threads (``raea serve --workers``).
- ``restart``: ``--restart-clients`` clients at ``--rate`` Hz; the server is killed (SIGKILL) after
  ``--restart-after`` seconds and started again on the same port; each client reconnects (a new
  ``WebsocketClientPolicy``, retried every 0.2 s). Reported: the outage each client saw (last reply before
  the kill to first reply after), requests that failed, and replies before and after.

Example (the run: ``raea train --demos DEMOS --bank BANK --steps 50 --out /tmp/serve-run``)::

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_serve.py --run /tmp/serve-run \
        --clients 8 --seconds 600 --out benchmarks/results/serve.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from raea.device import describe_machine

warnings.filterwarnings("ignore", message=r"connect\(\) must be used as a context manager")

INSTRUCTIONS = (
    "Pick the cube out of its bin and put it in the other bin.",
    "Open the drawer.",
    "Press the button from above.",
    "Close the box.",
    "Lock the door.",
    "Push the puck to the goal.",
    "Reach the goal.",
    "Turn the faucet on.",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``raea serve`` as a subprocess; ``cpu_s()`` is its user + system CPU seconds so far."""

    def __init__(self, run: str, port: int, threads: int, workers: int = 1) -> None:
        self.port = port
        cmd = [sys.executable, "-m", "raea.cli", "serve", "--policy", run, "--port", str(port)]
        cmd += ["--workers", str(workers)]
        self.started = time.perf_counter()
        with open(f"/tmp/bench-serve-{port}.log", "a") as log:
            self.proc = subprocess.Popen(
                [*cmd, "--threads", str(threads)], stdout=subprocess.DEVNULL, stderr=log
            )
        self.ready_s = self._wait_healthy()

    def _wait_healthy(self, timeout: float = 300.0) -> float:
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"raea serve exited with {self.proc.returncode}; see /tmp/bench-serve-{self.port}.log"
                )
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=1) as r:
                    if r.status == 200:
                        return time.perf_counter() - self.started
            except OSError:
                time.sleep(0.2)
        raise RuntimeError("raea serve did not become healthy in time")

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.kill()


def request(meta: dict[str, Any], rng: np.random.Generator, instruction: str, rid: str) -> dict[str, Any]:
    out: dict[str, Any] = {
        c["key"]: rng.integers(0, 256, (c["height"], c["width"], 3), dtype=np.uint8) for c in meta["cameras"]
    }
    out[meta["keys"]["proprio"]] = rng.uniform(-0.5, 0.5, meta["proprio_dim"]).astype(np.float32)
    out[meta["keys"]["instruction"]] = instruction
    out["request_id"] = rid
    return out


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


class Client(threading.Thread):
    """One paced client: sends at ``rate`` Hz until ``stop`` is set, checks every reply's id and episode."""

    def __init__(
        self,
        name: str,
        url: str,
        rate: float,
        instruction: str,
        stop: threading.Event,
        reconnect: bool,
        chunked: bool = False,
        phase: float = 0.0,
    ) -> None:
        super().__init__(daemon=True)
        self.phase = phase  # fraction of the period the schedule starts late
        self.name_, self.url, self.period, self.instruction = name, url, 1.0 / rate, instruction
        self.stop, self.reconnect, self.chunked = stop, reconnect, chunked
        self.horizon = 1  # actions a reply carries (set from the metadata)
        self.late = 0  # replies later than one control period after their slot (chunked)
        self.latencies: list[float] = []
        self.reply_times: list[float] = []
        self.server_ms: list[float] = []  # the server's own time (decode to reply), per reply
        self.infer_ms: list[float] = []  # of which the policy's inference
        self.sent = self.replied = self.mixed = self.failed = self.reconnects = 0
        self.errors: list[str] = []

    def _connect(self) -> WebsocketClientPolicy:
        while True:
            try:
                return WebsocketClientPolicy(self.url)
            except Exception:
                if not self.reconnect or self.stop.is_set():
                    raise
                time.sleep(0.2)

    def run(self) -> None:
        rng = np.random.default_rng(abs(hash(self.name_)) % 2**32)
        client = self._connect()
        meta = client.get_server_metadata()
        self.horizon = int(meta["action_horizon"])
        period = self.period * self.horizon if self.chunked else self.period
        episode: int | None = None
        start, i = time.perf_counter() + self.phase * period, 0
        while not self.stop.is_set():
            slot = start + i * period
            time.sleep(max(0.0, slot - time.perf_counter()))
            rid = f"{self.name_}-{i}"
            i += 1
            self.sent += 1
            obs = request(meta, rng, self.instruction, rid)  # the robot's observation, before the clock
            t = time.perf_counter()
            try:
                reply = client.infer(obs)
            except Exception as e:  # a dropped connection (the restart phase) or an error frame
                self.failed += 1
                self.errors.append(f"{type(e).__name__}: {str(e)[:100]}")
                if not self.reconnect:
                    return
                client, episode = self._connect(), None
                self.reconnects += 1
                continue
            now = time.perf_counter()
            self.late += now - max(slot, t) > self.period
            self.replied += 1
            self.latencies.append((now - t) * 1e3)
            self.reply_times.append(now)
            self.server_ms.append(float(reply["server_timing"]["total_ms"]))
            self.infer_ms.append(float(reply["server_timing"]["infer_ms"]))
            ep = reply.get("episode", {})
            if episode is None:
                episode = ep.get("index")
            good = (
                reply.get("request_id") == rid
                and ep.get("index") == episode
                and np.asarray(reply["actions"]).shape == (meta["action_horizon"], meta["action_dim"])
            )
            self.mixed += not good
        with contextlib.suppress(Exception):
            client._ws.close()


def run_clients(
    url: str,
    n: int,
    rate: float,
    seconds: float,
    reconnect: bool = False,
    during: Any = None,
    chunked: bool = False,
    stagger: bool = False,
) -> tuple[list[Client], float]:
    stop = threading.Event()
    phases = np.random.default_rng(0).uniform(0, 1, n) if stagger else np.zeros(n)
    clients = [
        Client(f"c{j}", url, rate, INSTRUCTIONS[j % len(INSTRUCTIONS)], stop, reconnect, chunked, phases[j])
        for j in range(n)
    ]
    t0 = time.perf_counter()
    for c in clients:
        c.start()
    if during is not None:
        during()
    time.sleep(max(0.0, seconds - (time.perf_counter() - t0)))
    stop.set()
    for c in clients:
        c.join(timeout=60)
    return clients, time.perf_counter() - t0


def summary(clients: list[Client], wall: float) -> dict[str, Any]:
    lat = [x for c in clients for x in c.latencies]
    sent, replied = sum(c.sent for c in clients), sum(c.replied for c in clients)
    return {
        "clients": len(clients),
        "seconds": round(wall, 1),
        "requests_sent": sent,
        "replies": replied,
        "dropped": sent - replied,
        "mixed_up": sum(c.mixed for c in clients),
        "rate_per_client_hz": round(replied / wall / len(clients), 2),
        "chunked": clients[0].chunked,
        "staggered": bool(any(c.phase > 0 for c in clients)),
        "control_steps_per_client_hz": round(
            sum(c.replied * c.horizon for c in clients) / wall / len(clients), 2
        ),
        "late_replies": sum(c.late for c in clients),
        "latency_ms_p50": pct(lat, 50),
        "latency_ms_p99": pct(lat, 99),
        "latency_ms_max": max(lat) if lat else None,
        "server_total_ms_p50": pct([x for c in clients for x in c.server_ms], 50),
        "server_infer_ms_p50": pct([x for c in clients for x in c.infer_ms], 50),
        "server_infer_ms_p99": pct([x for c in clients for x in c.infer_ms], 99),
    }


def phase_single(args: argparse.Namespace, port: int, result: dict[str, Any]) -> dict[str, Any]:
    server = Server(args.run, port, args.threads, args.workers)
    url = f"ws://127.0.0.1:{port}"
    meta = WebsocketClientPolicy(url).get_server_metadata()
    result["policy"] = {k: meta[k] for k in ("policy", "action_horizon", "chunk_length", "image_size")}
    result["server_ready_s"] = round(server.ready_s, 1)
    cpu0 = server.cpu_s()
    clients, wall = run_clients(url, 1, args.rate, args.single_requests / args.rate, chunked=args.chunked)
    out = {**summary(clients, wall), "server_cpu_pct": 100 * (server.cpu_s() - cpu0) / wall}
    server.stop()
    return out


def phase_concurrent(args: argparse.Namespace, port: int) -> dict[str, Any]:
    server = Server(args.run, port, args.threads, args.workers)
    cpu0, load0 = server.cpu_s(), os.getloadavg()
    url = f"ws://127.0.0.1:{port}"
    clients, wall = run_clients(
        url, args.clients, args.rate, args.seconds, chunked=args.chunked, stagger=args.stagger
    )
    out = {
        **summary(clients, wall),
        "target_rate_hz": args.rate,
        "server_cpu_pct": 100 * (server.cpu_s() - cpu0) / wall,
        "load_average_before": load0,
        "load_average_after": os.getloadavg(),
        "errors": sorted({e for c in clients for e in c.errors})[:5],
    }
    server.stop()
    return out


def phase_restart(args: argparse.Namespace, port: int) -> dict[str, Any]:
    box: dict[str, Any] = {"server": Server(args.run, port, args.threads, args.workers)}

    def restart() -> None:
        time.sleep(args.restart_after)
        box["killed_at"] = time.perf_counter()
        box["server"].kill()
        box["server"] = Server(args.run, port, args.threads, args.workers)
        box["back_at"] = time.perf_counter()

    url = f"ws://127.0.0.1:{port}"
    clients, wall = run_clients(
        url, args.restart_clients, args.rate, 2 * args.restart_after + 30, True, restart, args.chunked
    )
    killed = box["killed_at"]
    outages = []
    for c in clients:
        before = [t for t in c.reply_times if t <= killed]
        after = [t for t in c.reply_times if t > killed]
        outages.append(round(after[0] - before[-1], 2) if before and after else None)
    box["server"].stop()
    return {
        **summary(clients, wall),
        "server_restart_s": round(box["back_at"] - killed, 1),
        "outage_s_per_client": outages,
        "failed_requests": sum(c.failed for c in clients),
        "reconnects": sum(c.reconnects for c in clients),
        "replies_after_restart": [sum(t > killed for t in c.reply_times) for c in clients],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--single-requests", type=int, default=300)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--restart-clients", type=int, default=2)
    ap.add_argument("--restart-after", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--chunked", action="store_true")
    ap.add_argument("--stagger", action="store_true")
    ap.add_argument("--phases", default="single,concurrent,restart")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    phases = args.phases.split(",")
    result: dict[str, Any] = {
        "machine": describe_machine(),
        "load_average_start": os.getloadavg(),
        "run": args.run,
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    port = free_port()
    for name in ("single", "concurrent", "restart"):
        if name in phases:
            if name == "single":
                result[name] = phase_single(args, port, result)
            else:
                result[name] = (
                    phase_concurrent(args, port) if name == "concurrent" else phase_restart(args, port)
                )
            print(name, json.dumps(result[name]), flush=True)
    result["load_average_end"] = os.getloadavg()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
