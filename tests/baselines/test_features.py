"""Demo feature extraction: known values, cache reuse, episode selection and errors."""

import numpy as np
import pytest
from baseline_synth import CountingEncoder

from raea.baselines.features import load_demo_features, select_episodes
from raea.datasets import LeRobotDataset
from raea.errors import UserError


def test_features_are_per_camera_encodings_and_cached(tiny_demos, cache):
    enc = CountingEncoder()
    feats = load_demo_features(tiny_demos, encoder=enc, cache_dir=cache, progress=False)
    ds = LeRobotDataset(tiny_demos)
    ep0 = ds.load_episode(0)
    n0 = ep0.length
    assert feats.cameras == ("corner", "corner2") and feats.image_size == 64
    assert feats.features.shape == (n0 + ds.load_episode(1, images=False).length, 6)
    np.testing.assert_allclose(
        feats.features[:n0, :3], CountingEncoder().encode(ep0.images["corner"]), rtol=1e-6
    )
    np.testing.assert_allclose(
        feats.features[:n0, 3:], CountingEncoder().encode(ep0.images["corner2"]), rtol=1e-6
    )
    np.testing.assert_array_equal(feats.actions[:n0], ep0.actions)
    np.testing.assert_array_equal(feats.proprio[:n0], ep0.proprio)
    assert feats.tasks == ("drawer-open-v3",) and feats.num_demos == 2
    seen = enc.images
    assert seen == 2 * len(feats.actions)
    again = load_demo_features(tiny_demos, encoder=enc, cache_dir=cache, progress=False)
    assert enc.images == seen, "cached features were re-encoded"
    np.testing.assert_array_equal(again.features, feats.features)
    one_cam = load_demo_features(
        tiny_demos, cameras=["corner2"], encoder=enc, cache_dir=cache, progress=False
    )
    np.testing.assert_array_equal(one_cam.features, feats.features[:, 3:])  # new cache key: encoded afresh
    assert enc.images == seen + len(feats.actions)


def test_selection_and_errors(tiny_demos, cache):
    enc = CountingEncoder()
    one = load_demo_features(tiny_demos, demos_per_task=1, encoder=enc, cache_dir=cache, progress=False)
    assert one.episodes_per_task == {"drawer-open-v3": 1} and set(one.episode_index) == {0}
    with pytest.raises(UserError, match=r"only \{'drawer-open-v3': 2\}"):
        load_demo_features(tiny_demos, demos_per_task=3, encoder=enc, cache_dir=cache, progress=False)
    with pytest.raises(UserError, match="Did you mean 'corner2'"):
        load_demo_features(tiny_demos, cameras=["cornr2"], encoder=enc, cache_dir=cache, progress=False)
    with pytest.raises(UserError, match="hammer-v3"):
        load_demo_features(tiny_demos, tasks=["hammer-v3"], encoder=enc, cache_dir=cache, progress=False)


def test_select_episodes_takes_the_first_n_per_task():
    metas = [{"task": t} for t in ["a", "b", "a", "a", "b", "c"]]
    assert select_episodes(metas, ["a", "b"], 2) == [0, 1, 2, 4]
    assert select_episodes(metas, ["c"], None) == [5]
