"""The state encoder: random Fourier features whose inner products rank states by their L2 distance."""

from __future__ import annotations

import numpy as np
import pytest

from raea.encoders import EncoderError, MultiModalEncoder, StateEncoder


def test_unit_rows_deterministic_in_the_seed() -> None:
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (7, 39))
    a, b = StateEncoder(39).encode(x), StateEncoder(39).encode(x)
    assert a.shape == (7, 512) and a.dtype == np.float32
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(a, b)
    assert not np.allclose(StateEncoder(39, seed=1).encode(x), a)
    pooled, tokens = StateEncoder(39).encode_tokens(x)
    assert np.array_equal(pooled, a) and tokens.shape == (7, 1, 512)


def test_inner_product_ranks_like_l2_distance() -> None:
    """Candidates at known distances from a query, in random directions: the closer, the higher the
    inner product, from a demo's nearest frames (0.005-0.02) to another phase of the task (0.4); a state
    far beyond the longest scale is near 0 (not ranked)."""
    enc, rng = StateEncoder(39), np.random.default_rng(1)
    distances = np.asarray([0.0, 0.005, 0.02, 0.06, 0.15, 0.4])
    for _ in range(20):
        q = rng.uniform(-0.5, 0.5, 39)
        dirs = rng.standard_normal((len(distances), 39))
        cands = q + dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * distances[:, None]
        scores = enc.encode(cands) @ enc.encode(q[None])[0]
        assert np.all(np.diff(scores) < 0), scores
        assert scores[0] == pytest.approx(1.0, abs=1e-5)
        far = q + dirs[0] / np.linalg.norm(dirs[0]) * 2.0
        assert abs(float(enc.encode(far[None])[0] @ enc.encode(q[None])[0])) < 0.2


def test_identity_round_trips_and_names_every_parameter() -> None:
    enc = StateEncoder(39, dim=256, length_scales=(0.1,), seed=3)
    assert enc.identity == "state:random-fourier-features/v1:39:256:0.1:3"
    again = StateEncoder.from_identity(enc.identity)
    x = np.random.default_rng(2).standard_normal((3, 39))
    assert np.array_equal(again.encode(x), enc.encode(x))
    for bad in ("image:efficientnet", "state:random-fourier-features/v0:39:512:0.05:0", "state:x"):
        with pytest.raises(EncoderError, match="state encoder identity"):
            StateEncoder.from_identity(bad)


@pytest.mark.parametrize(
    ("states", "match"),
    [
        (np.zeros((2, 38)), r"\(B, 39\).*\(2, 38\)"),
        (np.zeros(39), r"\(B, 39\)"),
        (np.full((1, 39), np.nan), "NaN"),
        (np.asarray([["a"] * 39]), "numeric"),
    ],
)
def test_bad_states_are_refused_by_name(states: np.ndarray, match: str) -> None:
    with pytest.raises(EncoderError, match=match):
        StateEncoder(39).encode(states)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"state_dim": 0}, "state_dim"),
        ({"state_dim": 10**6}, "state_dim"),
        ({"state_dim": 4, "dim": 511}, "multiple"),
        ({"state_dim": 4, "length_scales": ()}, "length_scales"),
        ({"state_dim": 4, "length_scales": (0.1, -1.0)}, "length_scales"),
    ],
)
def test_bad_parameters_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(EncoderError, match=match):
        StateEncoder(**kwargs)


def test_fusion_keeps_state_inner_products_exactly() -> None:
    """512 features into the fusion's 512: the state space's projection is an isometry."""
    enc = StateEncoder(39)
    fused = MultiModalEncoder({"state": enc}, dim=512)
    x = enc.encode(np.random.default_rng(3).uniform(-0.5, 0.5, (5, 39)))
    p = fused.project("state", x)
    assert np.allclose(p @ p.T, x @ x.T, atol=1e-5)
    assert fused.identity()["encoders"]["state"]["space"] == "state"
