"""Key maps (checked against the run at start-up), the `raea serve` / `raea client` commands and the whole
loop without a robot: a toy-suite episode driven through the server by openpi-client, with a video."""

from __future__ import annotations

import json
import re
import socket

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from serve_synth import observation

from raea.cli import main
from raea.errors import UserError
from raea.serve.commands import load_served
from raea.serve.keymap import load_keymap
from raea.serve.server import PolicyServer, ServerThread

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

DROID = {
    "cameras": {"observation/exterior_image_1_left": "above", "observation/wrist_image_left": "tilted"},
    "proprio": "observation/joint_position",
    "instruction": "prompt",
}


def _droid(obs: dict) -> dict:
    return {
        "observation/exterior_image_1_left": obs["above"],
        "observation/wrist_image_left": obs["tilted"],
        "observation/joint_position": obs["proprio"],
        "prompt": obs["prompt"],
    }


def test_a_droid_style_key_map_feeds_the_runs_inputs(world, served, tmp_path) -> None:
    run, enc = world
    (tmp_path / "keys.json").write_text(json.dumps(DROID))
    droid = load_served(run, keys=tmp_path / "keys.json", encoder=enc)
    with ServerThread(PolicyServer(droid)) as srv:
        c = WebsocketClientPolicy(srv.url)
        meta = c.get_server_metadata()
        assert [cam["key"] for cam in meta["cameras"]] == list(DROID["cameras"])
        assert meta["keys"] == DROID
        got = [c.infer(_droid(observation(t)))["actions"] for t in range(3)]
        c._ws.close()
    session = served.new_session()
    for t, a in enumerate(got):
        np.testing.assert_allclose(a, session.infer(observation(t)).actions, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"cameras": {"a": "above", "b": "wrist"}}, r"camera\(s\) \['wrist'\] are not cameras of the run"),
        ({"cameras": {"a": "above"}}, r"missing \['tilted'\]"),
        ({"cameras": {"a": "above", "b": "above"}}, r"fed twice \['above'\]"),
        ({"proprio": "p", "prompts": "x"}, r"unknown field\(s\) \['prompts'\]"),
        ({"proprio": "above"}, r"feed more than one input"),
        ({"proprio": 3}, "must be a request key"),
        ([1, 2], "must be a JSON object"),
    ],
)
def test_key_maps_are_checked_against_the_run(tmp_path, keys, message) -> None:
    (tmp_path / "keys.json").write_text(json.dumps(keys))
    with pytest.raises(UserError, match=message):
        load_keymap(tmp_path / "keys.json", ("above", "tilted"))


def test_a_task_scoped_run_needs_the_task_key(world) -> None:
    run, enc = world
    scoped = load_served(run, scope="task", encoder=enc)
    assert scoped.keymap.task == "task"
    session = scoped.new_session()
    with pytest.raises(UserError, match=r"lacks key\(s\) \['task'\]"):
        session.infer(observation(0))
    assert session.infer({**observation(0), "task": "reach-right"}).actions.shape == (2, 2)


def test_serve_refuses_bad_options_in_one_line(world, tmp_path, capsys) -> None:
    run, _ = world
    (tmp_path / "keys.json").write_text(json.dumps({"cameras": {"x": "wrist"}}))
    (tmp_path / "random").mkdir()
    (tmp_path / "random" / "config.json").write_text(json.dumps({"policy_type": "random"}))
    cases = [
        (["--policy", str(tmp_path / "nope")], "does not exist"),
        (["--policy", str(run), "--keys", str(tmp_path / "keys.json")], "'wrist'"),
        (["--policy", str(run), "--keys", str(tmp_path / "none.json")], "does not exist"),
        (["--policy", str(run), "--max-message-mb", "0"], "--max-message-mb must be in"),
        (["--policy", str(run), "--port", "0"], "--port must be in 1..65535"),
        (["--policy", str(run), "--workers", "17"], "--workers must be in 1..16"),
        (["--policy", str(run), "--torch-threads", "0"], "--torch-threads must be in 1..64"),
        (["--policy", str(tmp_path / "random")], "serves RAEA runs"),
    ]
    for args, message in cases:
        assert main(["serve", *args]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("raea serve: error:") and message in err, err


def test_client_refuses_bad_options_in_one_line(capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    cases = [
        (["--task", "drawer-open-v3", "--server", "http://x:1"], "must be a websocket URL"),
        (["--task", "drawer-open-v3", "--server", f"ws://127.0.0.1:{closed}"], "cannot connect"),
        (["--task", "no-such-task"], "no-such-task"),
        (["--task", "drawer-open-v3", "--episodes", "0"], "--episodes must be in"),
    ]
    for args, message in cases:
        assert main(["client", *args]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("raea client: error:") and message in err, err


def test_raea_client_drives_a_toy_episode_through_the_server(server, tmp_path, capsys, caplog) -> None:
    import logging

    import toy_suite

    from raea.eval.video import read_mp4_frames
    from raea.sim.base import register_suite, unregister_suite

    caplog.set_level(logging.INFO, logger="raea.serve")
    register_suite(toy_suite.SUITE)
    try:
        video = tmp_path / "ep.mp4"
        args = ["client", "--suite", "toy", "--task", "reach-left", "--server", server.url]
        assert main([*args, "--video", str(video), "--episodes", "2", "--max-steps", "9"]) == 0
    finally:
        unregister_suite("toy")
    out = capsys.readouterr().out
    lines = re.findall(
        r"^episode \d \(env seed \d+\): (success|failure) after (\d+) steps, (\d+) requests", out, re.M
    )
    assert len(lines) == 2 and re.search(r"toy/reach-left: \d/2 successes through ws://", out), out
    # one session (a new episode on the server) per episode
    assert sum("session opened" in r.getMessage() for r in caplog.records) == 2
    outcome, steps, requests = lines[0]
    assert int(requests) == (int(steps) + 1) // 2  # 2 actions a reply, all executed
    assert outcome == "success" or int(steps) == 9
    frames = read_mp4_frames(video)
    assert frames.shape == (int(steps) + 1, 32, 64, 3)  # reset + each step, two cameras side by side


def test_serve_pins_the_encoders_threads_before_their_first_use() -> None:
    from raea.encoders import load_encoders
    from raea.serve.commands import _pin_threads

    enc = load_encoders(("text", "image"))  # lazy: no model is loaded here
    _pin_threads(enc, 1)
    assert {name: e.config.threads for name, e in enc.encoders.items()} == {"text": 1, "image": 1}


@pytest.mark.slow
def test_raea_client_drives_a_metaworld_episode(tmp_path, capsys) -> None:
    """The real simulator through the server: a tiny run with Meta-World's robot and camera names."""
    from serve_synth import make_run

    from raea.eval.video import read_mp4_frames
    from raea.sim.base import get_suite

    spec = get_suite("metaworld")
    task, cams = spec.tasks[0], spec.default_cameras[:2]
    run, enc = make_run(tmp_path, k=2, emb=spec.embodiment, cams={c: (32, 32) for c in cams}, task=task)
    with ServerThread(PolicyServer(load_served(run, encoder=enc))) as srv:
        video = tmp_path / "mw.mp4"
        args = ["client", "--suite", "metaworld", "--task", task, "--server", srv.url, "--max-steps", "8"]
        assert main([*args, "--video", str(video)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"after (\d+) steps, (\d+) requests", out) and f"metaworld/{task}: " in out
    assert read_mp4_frames(video).shape[1:] == (32, 64, 3)
