import numpy as np
import pytest

from raea.schema import MAX_DIM, EmbodimentSpec, Episode, SchemaError, make_fragments


def _spec(n_act: int = 4, n_prop: int = 4) -> EmbodimentSpec:
    return EmbodimentSpec("toy", tuple(f"a{i}" for i in range(n_act)), tuple(f"p{i}" for i in range(n_prop)))


def _episode(T: int = 10, spec: EmbodimentSpec | None = None) -> Episode:
    spec = spec or _spec()
    rng = np.random.default_rng(0)
    return Episode(
        source="toy",
        embodiment=spec,
        episode_id="toy/000000",
        task="reach",
        instructions=["reach the goal", "move to the target"],
        images={"cam": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8)},
        proprio=rng.normal(size=(T, spec.proprio_dim)).astype(np.float32),
        actions=rng.normal(size=(T, spec.action_dim)).astype(np.float32),
    )


def test_more_than_nine_dims_without_map_is_refused_and_names_dims():
    with pytest.raises(SchemaError, match=r"10 action dims.*a9"):
        _spec(n_act=10)


def test_explicit_map_pads_and_unpads():
    spec = EmbodimentSpec(
        "big", tuple(f"a{i}" for i in range(10)), ("p",), action_map=(0, 1, 2, 3, 4, 5, 6, 7, 8, -1)
    )
    x = np.arange(10, dtype=np.float32)[None]
    padded, mask = spec.pad_action(x)
    assert padded.shape == (1, MAX_DIM) and mask.all()
    back = spec.unpad_action(padded)
    np.testing.assert_array_equal(back[0, :9], x[0, :9])
    assert back[0, 9] == 0


def test_bad_map_slot_is_refused():
    with pytest.raises(SchemaError, match="outside"):
        EmbodimentSpec("x", ("a",), ("p",), action_map=(9,))
    with pytest.raises(SchemaError, match="reuses"):
        EmbodimentSpec("x", ("a", "b"), ("p",), action_map=(0, 0))


def test_pad_mask_marks_only_real_dims():
    padded, mask = _spec(4, 4).pad_action(np.ones((3, 4), np.float32))
    assert mask.tolist() == [True] * 4 + [False] * 5
    assert (padded[:, 4:] == 0).all()


def test_spec_roundtrips_through_dict():
    spec = EmbodimentSpec("x", ("a", "b"), ("p",), action_map=(1, 0))
    assert EmbodimentSpec.from_dict(spec.to_dict()) == spec


def test_episode_shape_errors_name_the_field():
    ep = _episode()
    with pytest.raises(SchemaError, match="proprio"):
        Episode(**{**ep.__dict__, "proprio": np.zeros((3, 4), np.float32)})
    with pytest.raises(SchemaError, match="images"):
        Episode(**{**ep.__dict__, "images": {"cam": np.zeros((10, 8, 8, 3), np.float32)}})
    with pytest.raises(SchemaError, match="instructions"):
        Episode(**{**ep.__dict__, "instructions": []})


def test_fragments_cover_every_step_and_pad_the_tail():
    ep = _episode(T=10)
    frags = make_fragments(ep, length=4, stride=4)
    assert [f.start for f in frags] == [0, 4, 8]
    assert [f.length for f in frags] == [4, 4, 2]
    last = frags[-1]
    assert last.step_mask.tolist() == [True, True, False, False]
    np.testing.assert_array_equal(last.actions[:2, :4], ep.actions[8:10])
    assert (last.actions[2:] == 0).all()
    np.testing.assert_array_equal(last.keyframe["cam"], ep.images["cam"][8])
    assert [f.instruction for f in frags] == ["reach the goal", "move to the target", "reach the goal"]


def test_fragments_refuse_unknown_camera():
    with pytest.raises(SchemaError, match="nope"):
        make_fragments(_episode(), 4, 4, cameras=["nope"])
