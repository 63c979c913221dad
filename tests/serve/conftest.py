"""Fixtures of the server tests: a tiny trained run, its served policy, and servers on loopback."""

from __future__ import annotations

import pytest
from serve_synth import make_run

from raea.serve.commands import load_served
from raea.serve.server import PolicyServer, ServerThread


@pytest.fixture(scope="session")
def world(tmp_path_factory):
    """``(RUN, encoder)`` of the tiny retrieving run."""
    return make_run(tmp_path_factory.mktemp("serve-world"), k=2)


@pytest.fixture(scope="session")
def served(world):
    run, enc = world
    return load_served(run, encoder=enc)


@pytest.fixture(scope="session")
def server(served):
    """An open server of the tiny run on a free loopback port (64 KiB message limit)."""
    with ServerThread(PolicyServer(served, max_message_bytes=64 << 10)) as thread:
        yield thread


@pytest.fixture
def client(server):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    c = WebsocketClientPolicy(server.url)
    yield c
    c._ws.close()
