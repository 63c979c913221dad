"""RUN-dir configs, load_policy dispatch, policy checksums and the leakage guard."""

import numpy as np
import pytest
from eval_synth import make_bank, make_run, write_demos

from raea.eval.leakage import LeakageError, check_leakage
from raea.eval.reference import ExpertPolicy, RandomPolicy
from raea.run import RunError, load_policy, policy_checksum, read_run_config
from raea.sim.base import SimError


def test_read_run_config_defaults_and_method(tmp_path):
    cfg = read_run_config(
        make_run(tmp_path, "a", {"policy_type": "raea", "retrieval": False, "num_demos": 10, "seed": 2})
    )
    assert (cfg.method, cfg.num_demos, cfg.seed, cfg.bank_path, cfg.cameras) == (
        "raea-noretrieval",
        10,
        2,
        None,
        (),
    )
    assert (
        read_run_config(make_run(tmp_path, "b", {"policy_type": "vinn", "method": "vinn-k4"})).method
        == "vinn-k4"
    )


def test_unknown_policy_type_suggests(tmp_path):
    run = make_run(tmp_path, "bad", {"policy_type": "expret"})
    with pytest.raises(RunError, match=r"'expret'.*Did you mean 'expert'"):
        read_run_config(run)


def test_missing_run_and_bad_json(tmp_path):
    with pytest.raises(RunError, match="nope"):
        read_run_config(tmp_path / "nope")
    (tmp_path / "j").mkdir()
    (tmp_path / "j" / "config.json").write_text("{")
    with pytest.raises(RunError, match="not valid JSON"):
        read_run_config(tmp_path / "j")


def test_load_policy_dispatch(expert_run, random_run):
    assert isinstance(load_policy(expert_run), ExpertPolicy)
    rnd = load_policy(random_run)
    assert isinstance(rnd, RandomPolicy)
    a = rnd.select_action({})
    assert a.dtype == np.float32 and a.shape == (4,) and np.all(np.abs(a) <= 1)


def test_expert_policy_acts_on_state():
    from raea.sim.metaworld import MetaWorldEnv

    with MetaWorldEnv("drawer-open-v3", render=False) as env:
        obs = env.reset(seed=5)
        got = ExpertPolicy().select_action({**obs, "task": "drawer-open-v3"})
        np.testing.assert_array_equal(got, env.expert_action(obs))
    with pytest.raises(SimError, match="drawer-open-v3"):
        ExpertPolicy().select_action({"task": "drawer-opn-v3", "state": obs["state"]})


def test_checksum_tracks_files_but_not_subfolders(tmp_path):
    run = make_run(tmp_path, "r", {"policy_type": "random"})
    c0 = policy_checksum(run)
    (run / "eval").mkdir()
    (run / "eval" / "x.json").write_text("{}")
    (run / ".config.json.tmp").write_text("junk")
    assert policy_checksum(run) == c0
    (run / "weights.npz").write_bytes(b"123")
    c1 = policy_checksum(run)
    (run / "weights.npz").write_bytes(b"124")
    assert len({c0, c1, policy_checksum(run)}) == 3


def test_leakage_guard_refuses_an_evaluated_task_in_the_bank(tmp_path):
    demos = write_demos(tmp_path / "d", [("hammer-v3", 1), ("drawer-open-v3", 2), ("door-open-v3", 3)])
    bank = make_bank(tmp_path, [demos])
    cfg = read_run_config(make_run(tmp_path, "p", {"policy_type": "random", "bank_path": str(bank)}))
    with pytest.raises(LeakageError, match=r"\['drawer-open-v3', 'hammer-v3'\]"):
        check_leakage(cfg, ["drawer-open-v3", "hammer-v3", "assembly-v3"], [1_000_000_000])
    check_leakage(cfg, ["assembly-v3"], [1_000_000_000])  # disjoint: allowed


def test_leakage_guard_needs_the_bank_to_exist(tmp_path):
    cfg = read_run_config(
        make_run(tmp_path, "p", {"policy_type": "random", "bank_path": str(tmp_path / "gone")})
    )
    with pytest.raises(LeakageError, match="gone"):
        check_leakage(cfg, ["assembly-v3"], [1_000_000_000])


def _drawer_demos(path, seeds):
    """A LeRobot dataset of tiny drawer-open-v3 episodes started at ``seeds``."""
    return write_demos(path, [("drawer-open-v3", s) for s in seeds])


def test_leakage_guard_refuses_demos_recorded_at_an_evaluation_seed(tmp_path):
    demos = _drawer_demos(tmp_path / "demos", [7, 1_000_000_001])
    cfg = read_run_config(make_run(tmp_path, "p", {"policy_type": "mlp", "demos_path": str(demos)}))
    with pytest.raises(LeakageError, match=r"\('drawer-open-v3', 1000000001\)"):
        check_leakage(cfg, ["drawer-open-v3"], [1_000_000_000, 1_000_000_001])
    check_leakage(cfg, ["drawer-open-v3"], [1_000_000_000])  # other eval seeds: allowed
    check_leakage(cfg, ["hammer-v3"], [1_000_000_001])  # same seed, other task: a different episode


def test_validation_may_use_a_same_task_bank_whose_episodes_start_elsewhere(tmp_path):
    import shutil

    src = _drawer_demos(tmp_path / "bank-demos", [3, 4])
    bank = make_bank(tmp_path, [src])
    cfg = read_run_config(make_run(tmp_path, "p", {"policy_type": "random", "bank_path": str(bank)}))
    with pytest.raises(LeakageError, match="evaluated task"):
        check_leakage(cfg, ["drawer-open-v3"], [10, 11])  # an evaluation never allows it
    check_leakage(cfg, ["drawer-open-v3"], [10, 11], task_in_bank=True)
    with pytest.raises(LeakageError, match=r"\('drawer-open-v3', 4\)"):
        check_leakage(cfg, ["drawer-open-v3"], [4, 10], task_in_bank=True)
    shutil.move(src, tmp_path / "moved")
    with pytest.raises(LeakageError, match="bank-demos"):
        check_leakage(cfg, ["drawer-open-v3"], [10, 11], task_in_bank=True)


def test_every_policy_kind_is_named_loadable_and_has_its_requirements() -> None:
    from raea.run import POLICY_KINDS, POLICY_TYPES, REQUIRED

    assert set(POLICY_TYPES) == set(POLICY_KINDS) == set(REQUIRED)
