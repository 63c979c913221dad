"""Per-embodiment normalisation: known stats, round trip, missing embodiment is an error."""

import numpy as np
import pytest

from raea.errors import UserError
from raea.policy.normalize import Normalizer, compute_normalizer
from raea.schema import MAX_DIM


def _actions() -> np.ndarray:
    rng = np.random.default_rng(0)
    a = np.zeros((1000, MAX_DIM), np.float32)
    a[:, :3] = rng.normal([1.0, -2.0, 0.5], [2.0, 0.5, 1.0], size=(1000, 3))
    return a


def _normalizer() -> Normalizer:
    mask = np.zeros(MAX_DIM, bool)
    mask[:3] = True
    a = _actions()
    p = np.zeros((1000, MAX_DIM), np.float32)
    p[:, :3] = 5.0  # constant: std floored, not zero
    return compute_normalizer({"sawyer": {"action": (a, mask), "proprio": (p, mask)}})


def test_known_stats_and_round_trip(tmp_path) -> None:
    n = _normalizer()
    s = n.get("action", "sawyer")
    a = _actions().astype(np.float64)
    np.testing.assert_allclose(s.mean[:3], a[:, :3].mean(0), rtol=1e-6)
    np.testing.assert_allclose(s.std[:3], a[:, :3].std(0), rtol=1e-6)
    assert np.all(s.mean[3:] == 0) and np.all(s.std[3:] == 1)
    assert np.all(np.isfinite(n.get("proprio", "sawyer").std))
    x = np.random.default_rng(1).normal(size=(4, 2, 6, MAX_DIM)).astype(np.float32)
    names = np.array([["sawyer"] * 2] * 4)
    y = n.normalize("action", x, names)
    np.testing.assert_allclose(n.denormalize("action", y, "sawyer"), x, atol=1e-5)
    n.save(tmp_path / "stats.json")
    m = Normalizer.load(tmp_path / "stats.json")
    np.testing.assert_array_equal(m.normalize("action", x, "sawyer"), n.normalize("action", x, "sawyer"))


def test_missing_embodiment_is_an_error_with_suggestion() -> None:
    n = _normalizer()
    with pytest.raises(UserError, match="sawyr.*'sawyer'"):
        n.normalize("action", np.zeros((2, MAX_DIM)), "sawyr")
    with pytest.raises(UserError, match="franka"):
        n.normalize("proprio", np.zeros((2, MAX_DIM)), np.array(["sawyer", "franka"]))
