"""RAEAConfig validation: bad values raise UserError naming the value."""

import pytest

from raea.errors import UserError
from raea.policy.configuration_raea import RAEAConfig


def test_defaults_are_valid_and_round_trip() -> None:
    c = RAEAConfig()
    assert RAEAConfig.from_dict(c.to_dict()) == c
    assert c.retrieval and not RAEAConfig(k=0).retrieval


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"cross_attention": "literl"}, "'literal'"),
        ({"status": "no_propio"}, "'no_proprio'"),
        ({"d_model": 130, "n_heads": 4}, "130"),
        ({"sc_rates": (1, 2)}, "n_heads=4"),
        ({"sc_rates": (1, 2, 0, 4)}, "[0]"),
        ({"k": -1}, "-1"),
        ({"dropout": 1.5}, "1.5"),
        ({"chunk": 0}, "chunk"),
        ({"use_instruction": False, "use_observation": False, "use_proprio": False}, "at least one"),
        ({"fragment_tokens": "names"}, "'names'"),
        ({"fragment_tokens": "status", "status": "no_action_proprio"}, "nothing"),
    ],
)
def test_bad_values_are_named(kwargs: dict, needle: str) -> None:
    with pytest.raises(UserError) as err:
        RAEAConfig(**kwargs)
    assert needle in str(err.value)


def test_unknown_field_in_dict_suggests() -> None:
    with pytest.raises(UserError, match="d_model"):
        RAEAConfig.from_dict({"d_modle": 64})


def test_tokens_per_fragment_follows_status() -> None:
    L = 8
    assert RAEAConfig(fragment_length=L).tokens_per_fragment() == 2 + L + 1 + L + 1
    assert RAEAConfig(fragment_length=L, status="no_proprio").tokens_per_fragment() == 2 + L + 1
    assert RAEAConfig(fragment_length=L, status="no_action_proprio").tokens_per_fragment() == 3


def test_tokens_per_fragment_follows_fragment_tokens() -> None:
    L = 8
    status = L + 1 + L + 1  # actions, state token, proprio, policy token
    assert RAEAConfig(fragment_length=L, fragment_tokens="status").tokens_per_fragment() == status
    assert RAEAConfig(fragment_length=L, fragment_tokens="relative").tokens_per_fragment() == 1 + status
    assert RAEAConfig(fragment_length=L).tokens_per_fragment() == 2 + status
    assert RAEAConfig(fragment_tokens="relative").needs_query_obs
    assert not RAEAConfig(fragment_tokens="relative", k=0).needs_query_obs
    assert not RAEAConfig(fragment_tokens="status").needs_query_obs
