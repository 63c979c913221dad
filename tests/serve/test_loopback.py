"""The real openpi-client against `raea serve` on loopback: metadata, inference, sessions, errors, access."""

from __future__ import annotations

import threading
import urllib.request

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from serve_synth import observation

from raea.serve.server import PolicyServer, ServerThread

# openpi-client 0.1.2 calls websockets' connect() outside a context manager (deprecated in websockets 17.1)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def test_metadata_on_connect(client, served) -> None:
    meta = client.get_server_metadata()
    assert meta["server"] == "raea" and meta["policy"]["kind"] == "raea" and meta["policy"]["k"] == 2
    assert meta["embodiment"]["name"] == "toy-point" and meta["action_dim"] == 2 and meta["proprio_dim"] == 2
    assert meta["chunk_length"] == 2 and meta["action_horizon"] == served.policy.n_action_steps == 2
    assert [(c["key"], c["camera"], c["height"], c["width"]) for c in meta["cameras"]] == [
        ("above", "above", 32, 32),
        ("tilted", "tilted", 32, 32),
    ]
    assert meta["instruction"]["key"] == "prompt" and meta["instruction"]["new_episode_on_change"] is True
    assert meta["instruction"]["query"] == "both"


def test_inference_returns_the_policys_chunk_in_robot_units(client, served) -> None:
    reply = client.infer({**observation(0), "request_id": 41})
    acts = reply["actions"]
    assert acts.shape == (2, 2) and acts.dtype == np.float32 and np.isfinite(acts).all()
    assert reply["request_id"] == 41 and reply["episode"] == {"index": 1, "new": True, "step": 2}
    assert reply["server_timing"]["infer_ms"] > 0
    # the same as the policy itself, raw (de-normalised) actions of a fresh episode's first chunk
    own = served.policy.new_session()
    expect = own.predict_chunk(
        {"images": {c: observation(0)[c] for c in ("above", "tilted")}, "proprio": observation(0)["proprio"]},
        "move the point left",
        first_frame=True,
    )
    np.testing.assert_allclose(acts, expect[:2], rtol=1e-5, atol=1e-6)


def test_first_query_has_the_instruction_later_ones_the_observation_only(client, served, monkeypatch) -> None:
    retriever = served.policy.retriever
    seen: list[bool] = []
    real = retriever.query_vectors

    def spy(**inputs):
        seen.append("instr_vec" in inputs)
        return real(**inputs)

    monkeypatch.setattr(retriever, "query_vectors", spy)
    episodes = [client.infer(observation(t))["episode"] for t in range(3)]
    episodes.append(client.infer(observation(3, instruction="move the point up"))["episode"])
    episodes.append(client.infer(observation(4, instruction="move the point up"))["episode"])
    assert seen == [True, False, False, True, False]  # paper §3.2: instruction + observation first
    assert [(e["index"], e["new"], e["step"]) for e in episodes] == [
        (1, True, 2),
        (1, False, 4),
        (1, False, 6),
        (2, True, 2),  # a changed instruction starts a new episode
        (2, False, 4),
    ]


@pytest.mark.parametrize("workers", [1, 3])
def test_concurrent_sessions_never_mix(served, workers) -> None:
    """Clients at once with different instructions get exactly what each would get alone, whether the
    server answers them one at a time or on several inference threads at once."""
    plans = {
        "left": [observation(t, instruction="move the point left") for t in range(8)],
        "right": [observation(100 + t, instruction="move the point right") for t in range(8)],
        "up": [observation(200 + t, instruction="move the point up") for t in range(8)],
    }
    alone = {}
    for name, requests in plans.items():
        session = served.new_session()
        alone[name] = [session.infer(r).actions for r in requests]
    got: dict[str, list] = {}
    barrier = threading.Barrier(len(plans))
    server = ServerThread(PolicyServer(served, workers=workers)).start()

    def drive(name: str) -> None:
        c = WebsocketClientPolicy(server.url)
        barrier.wait()
        got[name] = [c.infer({**r, "request_id": f"{name}-{i}"}) for i, r in enumerate(plans[name])]
        c._ws.close()

    threads = [threading.Thread(target=drive, args=(n,)) for n in plans]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    server.stop()
    for name in plans:
        assert [r["request_id"] for r in got[name]] == [f"{name}-{i}" for i in range(8)]
        assert [r["episode"]["index"] for r in got[name]] == [1] * 8
        for a, b in zip(got[name], alone[name], strict=True):
            # (to float rounding: the server thread and this one may reduce with other thread counts)
            np.testing.assert_allclose(a["actions"], b, rtol=1e-5, atol=1e-6)


def test_an_error_is_a_text_frame_and_the_session_goes_on(client) -> None:
    bad = observation(0)
    del bad["tilted"]
    with pytest.raises(RuntimeError, match=r"lacks key\(s\) \['tilted'\]"):
        client.infer(bad)
    assert client.infer(observation(1))["actions"].shape == (2, 2)


def test_api_key(served) -> None:
    import websockets.sync.client
    from websockets.exceptions import InvalidStatus

    with ServerThread(PolicyServer(served, api_key="s3cret")) as srv:
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus, match="401"):
                WebsocketClientPolicy(srv.url, api_key=key)
        c = WebsocketClientPolicy(srv.url, api_key="s3cret")  # sends Authorization: Api-Key s3cret
        assert c.infer(observation(0))["actions"].shape == (2, 2)
        c._ws.close()
        with websockets.sync.client.connect(srv.url, additional_headers={"Api-Key": "s3cret"}) as ws:
            ws.recv()  # the metadata: the plain Api-Key header is accepted too
        # the health check needs no key
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200


def test_healthz(server) -> None:
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"ok\n"


def test_a_retrieval_off_run_is_served_too(tmp_path) -> None:
    from serve_synth import make_run

    from raea.serve.commands import load_served

    run, enc = make_run(tmp_path, k=0)  # plain BC: the same network without retrieval
    with ServerThread(PolicyServer(load_served(run, encoder=enc))) as srv:
        c = WebsocketClientPolicy(srv.url)
        meta = c.get_server_metadata()
        assert meta["policy"]["retrieval"] is False and meta["policy"]["k"] == 0
        assert c.infer(observation(0))["actions"].shape == (2, 2)
        c._ws.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_message_bytes": 0}, "size limit must be in"),
        ({"api_key": " "}, "must not be empty"),
        ({"workers": 0}, "workers must be in 1..16"),
    ],
)
def test_server_options_are_checked(served, kwargs, message) -> None:
    from raea.errors import UserError

    with pytest.raises(UserError, match=message):
        PolicyServer(served, **kwargs)
