"""Lazy rendering: the cameras render only for the observations a policy reads, with unchanged results."""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import pytest

from raea.eval.pool import RolloutOutcome, run_episode
from raea.eval.reference import ExpertPolicy, RandomPolicy
from raea.run import needs_observation
from raea.sim.metaworld import EVAL_SEED_BASE, MetaWorldEnv

TASK = "drawer-open-v3"
INSTRUCTION = "Open the drawer."


class ChunkPolicy:
    """Plays chunks of ``n`` actions computed from the images and the state; records every action."""

    def __init__(self, cameras: Sequence[str], n: int = 4, honest: bool = True) -> None:
        self.cameras, self.n, self.honest = list(cameras), n, honest
        self.actions: list[np.ndarray] = []
        self.looks = 0
        self.reset()

    def reset(self) -> None:
        self._queue: list[np.ndarray] = []

    def needs_observation(self) -> bool:
        return not self._queue if self.honest else False

    def select_action(self, observation: dict) -> np.ndarray:
        if not self._queue:
            self.looks += 1
            images = observation["images"]
            means = np.array([images[c].mean() / 255.0 for c in self.cameras])  # KeyError if not rendered
            state = np.asarray(observation["state"][:4], np.float64)
            base = np.tanh(state * 3.0 + means.sum() - 1.0)
            self._queue = [np.clip(base * (1.0 - 0.2 * i), -1, 1).astype(np.float32) for i in range(self.n)]
        action = self._queue.pop(0)
        self.actions.append(action)
        return action


def _count_renders(env: MetaWorldEnv) -> list[int]:
    """Wraps ``env._observe``; the returned list counts the observations that hold images."""
    count = [0]
    observe = env._observe

    def counting(state: np.ndarray) -> dict:
        obs = observe(state)
        count[0] += bool(obs["images"])
        return obs

    env._observe = counting  # type: ignore[method-assign]
    return count


def _rollout(policy, env: MetaWorldEnv, lazy: bool, max_steps: int, **kw) -> tuple[RolloutOutcome, int]:
    count = _count_renders(env)
    ep = run_episode(policy, env, TASK, EVAL_SEED_BASE + 7, INSTRUCTION, max_steps, lazy_render=lazy, **kw)
    del env._observe  # back to the class method
    return ep, count[0]


def test_lazy_rendering_gives_the_same_rollout_with_fewer_renders():
    cams = ("corner", "topview")
    with MetaWorldEnv(TASK, cameras=cams, size=32) as env:
        every_policy, lazy_policy = ChunkPolicy(cams), ChunkPolicy(cams)
        every, every_renders = _rollout(every_policy, env, lazy=False, max_steps=41)
        lazy, lazy_renders = _rollout(lazy_policy, env, lazy=True, max_steps=41)
        assert env.rendering  # render state restored
    assert (lazy.success, lazy.steps) == (every.success, every.steps) and every.steps == 41
    np.testing.assert_array_equal(np.stack(lazy_policy.actions), np.stack(every_policy.actions))
    assert lazy_policy.looks == every_policy.looks == 11
    assert every_renders == 42  # reset + every step
    assert lazy_renders == 11  # reset + before each of the other 10 chunks; never the unread last step


def test_a_policy_that_misreports_fails_loudly_and_restores_rendering():
    cams = ("corner",)
    with MetaWorldEnv(TASK, cameras=cams, size=32) as env:
        with pytest.raises(KeyError, match="corner"):
            run_episode(ChunkPolicy(cams, honest=False), env, TASK, EVAL_SEED_BASE, INSTRUCTION, 10)
        assert env.rendering


def test_videos_and_policies_without_the_method_render_every_step():
    cams = ("corner",)

    class Opaque:  # no needs_observation: always treated as looking
        def __init__(self) -> None:
            self.inner = ChunkPolicy(cams)

        def reset(self) -> None:
            self.inner.reset()

        def select_action(self, observation: dict) -> np.ndarray:
            assert observation["images"], "an opaque policy must always get images"
            return self.inner.select_action(observation)

    assert needs_observation(Opaque()) is True
    assert needs_observation(ExpertPolicy()) is False and needs_observation(RandomPolicy()) is False
    with MetaWorldEnv(TASK, cameras=cams, size=32) as env:
        _, renders = _rollout(Opaque(), env, lazy=True, max_steps=9)
        assert renders == 9  # reset + steps 1..8; the observation after the last step is never read
        ep, renders = _rollout(ChunkPolicy(cams), env, lazy=True, max_steps=9, video_cameras=cams)
        assert renders == 10 and ep.frames is not None and len(ep.frames) == 10
        env.set_rendering(False)  # a caller that turned rendering off keeps it off
        ep, renders = _rollout(RandomPolicy(seed=0), env, lazy=True, max_steps=9)
        assert renders == 0 and not env.rendering


# --- a real (tiny, untrained) RAEA policy with stand-in encoders ----------------------------------------


class _FakeText:
    modality, dim, identity = "text", 24, "text:fake-lazy:v1"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        rows = [np.random.default_rng(zlib.crc32(t.encode())).standard_normal(self.dim) for t in texts]
        x = np.stack(rows).astype(np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)


class _FakeImage:
    modality, dim, identity = "image", 32, "image:fake-lazy-tokens:v1"

    def __init__(self) -> None:
        self.w = np.random.default_rng(3).standard_normal((3, self.dim)).astype(np.float32)

    def encode_tokens(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b, h, w, _ = images.shape
        blocks = images.reshape(b, 4, h // 4, 4, w // 4, 3).mean(axis=(2, 4)).reshape(b, 16, 3) / 255.0
        tokens = ((blocks - 0.5) @ self.w).astype(np.float32)
        return tokens.mean(axis=1), tokens

    def encode(self, images: np.ndarray) -> np.ndarray:
        return self.encode_tokens(images)[0]


def _tiny_raea(cameras: Sequence[str]):
    import torch

    from raea.encoders import MultiModalEncoder
    from raea.policy.configuration_raea import RAEAConfig
    from raea.policy.modeling_raea import RAEAGenerator
    from raea.policy.normalize import compute_normalizer
    from raea.policy.policy import RAEAPolicy
    from raea.sim.metaworld import EMBODIMENT

    torch.manual_seed(0)
    config = RAEAConfig(
        d_model=16,
        n_heads=2,
        sc_rates=(1, 2),
        k=0,
        chunk=4,
        n_cameras=len(cameras),
        image_tokens=16,
        obs_dim=_FakeImage.dim,
        instr_dim=_FakeText.dim,
        dropout=0.0,
    )
    rng = np.random.default_rng(0)
    actions, amask = EMBODIMENT.pad_action(rng.uniform(-1, 1, (50, 4)).astype(np.float32))
    proprio, pmask = EMBODIMENT.pad_proprio(rng.uniform(-1, 1, (50, 4)).astype(np.float32))
    normalizer = compute_normalizer(
        {EMBODIMENT.name: {"action": (actions, amask), "proprio": (proprio, pmask)}}
    )
    encoder = MultiModalEncoder({"text": _FakeText(), "image": _FakeImage()}, dim=16)
    return RAEAPolicy(RAEAGenerator(config), normalizer, EMBODIMENT, list(cameras), encoder, n_action_steps=4)


def test_raea_policy_needs_an_observation_once_per_chunk():
    cams = ("corner", "topview")
    policy = _tiny_raea(cams)
    assert policy.needs_observation()
    with MetaWorldEnv(TASK, cameras=cams, size=32) as env:
        obs = env.reset(seed=EVAL_SEED_BASE)
        wants = []
        for _ in range(8):
            policy.select_action({**obs, "instruction": INSTRUCTION, "task": TASK})
            wants.append(policy.needs_observation())
            obs, *_ = env.step(np.zeros(4, np.float32))
    assert wants == [False, False, False, True] * 2
    policy.reset()
    assert policy.needs_observation()


def test_raea_rollout_is_unchanged_by_lazy_rendering():
    cams = ("corner", "topview")
    policy = _tiny_raea(cams)
    with MetaWorldEnv(TASK, cameras=cams, size=32) as env:
        runs = {}
        for lazy in (False, True):
            actions: list[np.ndarray] = []
            select = policy.select_action

            def recording(observation, select=select, actions=actions):
                actions.append(select(observation))
                return actions[-1]

            policy.select_action = recording  # type: ignore[method-assign]
            ep, renders = _rollout(policy, env, lazy=lazy, max_steps=30)
            del policy.select_action
            runs[lazy] = (ep.success, ep.steps, np.stack(actions), renders)
    (s0, n0, a0, r0), (s1, n1, a1, r1) = runs[False], runs[True]
    assert (s1, n1) == (s0, n0)
    np.testing.assert_array_equal(a1, a0)
    assert (r0, r1) == (31, 8)  # reset + 30 steps vs reset + one per later chunk (steps 4, 8, ..., 28)
