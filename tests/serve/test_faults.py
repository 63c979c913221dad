"""Bad input, one test per kind: each gets a clear error reply, and the server and other sessions go on."""

from __future__ import annotations

import os
import struct

import msgpack
import numpy as np
import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from serve_synth import observation
from websockets.exceptions import ConnectionClosedError

from raea.policy.batch import resize_image

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def _raw_reply(client: WebsocketClientPolicy, data: bytes | str) -> str | bytes:
    client._ws.send(data)
    return client._ws.recv()


def _still_serving(server, client: WebsocketClientPolicy | None = None) -> None:
    """The faulty session (when given) and a brand-new one are both answered."""
    if client is not None:
        assert client.infer(observation(7))["actions"].shape == (2, 2)
    other = WebsocketClientPolicy(server.url)
    assert other.infer(observation(8))["actions"].shape == (2, 2)
    other._ws.close()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"drop": "proprio"}, r"lacks key\(s\) \['proprio'\]"),
        ({"drop": "prompt"}, r"lacks key\(s\) \['prompt'\]"),
    ],
)
def test_missing_keys(server, client, change, message) -> None:
    obs = observation(0)
    del obs[change["drop"]]
    with pytest.raises(RuntimeError, match=message):
        client.infer(obs)
    _still_serving(server, client)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("above", np.zeros((32, 32, 4), np.uint8), r"must be \(H, W, 3\) RGB, got shape \(32, 32, 4\)"),
        ("above", np.zeros((3, 32, 32), np.uint8), "channels first"),
        ("above", np.zeros((32, 32), np.uint8), r"got shape \(32, 32\)"),
        ("proprio", np.zeros(3, np.float32), r"must have shape \(2,\), got \(3,\)"),
        ("proprio", np.zeros((1, 2), np.float32), r"must have shape \(2,\)"),
    ],
)
def test_wrong_shapes(server, client, key, value, message) -> None:
    with pytest.raises(RuntimeError, match=message):
        client.infer({**observation(0), key: value})
    _still_serving(server, client)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("above", np.zeros((32, 32, 3), np.float32), "must be uint8"),
        ("proprio", np.zeros(2, np.int64), "must be a float array, got dtype int64"),
        ("prompt", 5, "must be a non-empty string"),
        ("prompt", "   ", "must be a non-empty string"),
        ("above", "not an image", r"must be an \(H, W, 3\) uint8 array"),
    ],
)
def test_wrong_dtypes(server, client, key, value, message) -> None:
    with pytest.raises(RuntimeError, match=message):
        client.infer({**observation(0), key: value})
    _still_serving(server, client)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf(server, client, bad) -> None:
    with pytest.raises(RuntimeError, match="holds NaN or inf"):
        client.infer({**observation(0), "proprio": np.array([0.1, bad], np.float32)})
    _still_serving(server, client)


def test_another_image_size_is_resized_as_in_training(client, served) -> None:
    big = observation(0, size=(48, 40))
    reply = client.infer(big)
    small = {**big, **{c: resize_image(big[c], (32, 32)) for c in ("above", "tilted")}}
    expect = served.new_session().infer(small).actions
    np.testing.assert_allclose(reply["actions"], expect, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("size", "message"), [((0, 32), "each side must be in 1..4096"), ((5000, 1), "each side must be in")]
)
def test_an_image_size_resize_cannot_handle(server, client, size, message) -> None:
    with pytest.raises(RuntimeError, match=message):
        client.infer({**observation(0), "above": np.zeros((*size, 3), np.uint8)})
    _still_serving(server, client)


def test_an_oversized_message_is_refused_and_the_session_goes_on(server, client) -> None:
    """The server's limit here is 64 KiB: a 100 kB message gets a text frame naming both sizes."""
    with pytest.raises(RuntimeError, match=r"request of \d+ bytes is over the limit of 65536 bytes"):
        client.infer({**observation(0), "extra": np.zeros(100_000, np.uint8)})
    _still_serving(server, client)


def test_a_far_oversized_message_closes_only_its_connection(server, client) -> None:
    """Over 4 times the limit (here 256 KiB) the message is not read: its connection closes with 1009."""
    with pytest.raises(ConnectionClosedError) as info:
        client.infer({**observation(0), "extra": np.zeros(300_000, np.uint8)})
    assert info.value.rcvd is not None and info.value.rcvd.code == 1009
    _still_serving(server)


def test_malformed_msgpack(server, client) -> None:
    for data in (b"\x82\xa1a", b"\xc1", msgpack.packb({"a": 1}) + b"\x00"):
        reply = _raw_reply(client, data)
        assert isinstance(reply, str) and ("not valid msgpack" in reply or "not one msgpack message" in reply)
    reply = _raw_reply(client, msgpack.packb([1, 2, 3]))
    assert isinstance(reply, str) and "must be a msgpack map" in reply
    _still_serving(server, client)


def test_binary_garbage(server, client) -> None:
    rng = np.random.default_rng(0)
    for n in (1, 17, 4096):
        reply = _raw_reply(client, rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        assert isinstance(reply, str) and reply.startswith("raea serve: error:"), reply
    reply = _raw_reply(client, "a text frame")
    assert isinstance(reply, str) and "binary msgpack frames" in reply
    _still_serving(server, client)


def test_wire_level_faults_are_named(server, client) -> None:
    good = msgpack_numpy.packb(observation(0))
    assert isinstance(_raw_reply(client, good), bytes)
    short = dict(msgpack.unpackb(good, raw=False))
    short["proprio"] = {b"__ndarray__": True, b"data": b"\x00" * 7, b"dtype": "<f4", b"shape": [2]}
    reply = _raw_reply(client, msgpack.packb(short))
    assert isinstance(reply, str) and "needs 8 data bytes, got 7" in reply
    short["proprio"] = {b"__ndarray__": True, b"data": b"\x00" * 16, b"dtype": "|O", b"shape": [2]}
    reply = _raw_reply(client, msgpack.packb(short))
    assert isinstance(reply, str) and "not allowed" in reply
    _still_serving(server, client)


def test_client_disconnecting_mid_message(server) -> None:
    ws = websockets.sync.client.connect(server.url, compression=None)
    ws.recv()  # the metadata
    # a masked binary frame announcing 1000 bytes, of which 10 are sent before the socket goes away
    header = bytes([0x82, 0x80 | 126]) + struct.pack("!H", 1000) + os.urandom(4)
    ws.socket.sendall(header + b"\x00" * 10)
    ws.socket.close()
    _still_serving(server)
