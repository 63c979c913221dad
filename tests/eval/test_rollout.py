"""The harness in the real simulator: known answers (expert ~100%, random 0%), resume, grow, recompute, videos."""

import json

import numpy as np
import pytest
from eval_synth import make_run

import raea.eval.pool as pool
from raea.cli import main
from raea.errors import UserError
from raea.eval.cells import CellKey, cell_path
from raea.eval.rollout import evaluate_policy, rollout_from_seeds, validation_seeds
from raea.eval.video import read_mp4_frames
from raea.run import load_policy
from raea.sim.base import SEED_STRIDE, SimError, get_suite
from raea.sim.collect import episode_seed
from raea.sim.metaworld import EVAL_SEED_BASE

eval_env_seed = get_suite("metaworld").eval_env_seed

TASK = "drawer-open-v3"


def test_eval_seeds_are_disjoint_from_demo_seeds():
    seeds = {eval_env_seed(s, r) for s in range(3) for r in range(50)}
    assert len(seeds) == 150 and min(seeds) == EVAL_SEED_BASE
    assert eval_env_seed(1, 0) == EVAL_SEED_BASE + SEED_STRIDE
    with pytest.raises(SimError, match="rollout_index"):
        eval_env_seed(0, SEED_STRIDE)


def test_expert_succeeds_and_random_fails(tmp_path, expert_run, random_run):
    out = tmp_path / "out"
    expert = evaluate_policy(
        expert_run, [TASK], out=out, rollouts=3, seeds=[0], videos=1, workers=1, progress=False
    )
    (cell,) = expert.cells
    assert (cell.successes, cell.n) == (3, 3)
    assert all(
        r.env_seed >= EVAL_SEED_BASE and r.steps < 500 for r in cell.rollouts
    )  # stopped at first success
    assert len({r.env_seed for r in cell.rollouts}) == 3
    video = out / cell.rollouts[0].video
    frames = read_mp4_frames(video)
    assert frames.shape == (cell.rollouts[0].steps + 1, 64, 64, 3)
    assert cell.rollouts[1].video is None
    rnd = evaluate_policy(
        random_run, [TASK], out=out, rollouts=3, seeds=[0], videos=0, workers=1, progress=False
    )
    (cell,) = rnd.cells
    assert (cell.successes, cell.n) == (0, 3)
    assert all(r.steps == 500 for r in cell.rollouts)


def test_resume_skips_finished_cells_grows_larger_ones_and_recomputes_changed_ones(tmp_path, expert_run):
    out = tmp_path / "out"
    kw = dict(out=out, seeds=[0], videos=0, workers=1, progress=False)
    first = evaluate_policy(expert_run, [TASK], rollouts=2, **kw)
    assert (first.executed_rollouts, first.reused_cells) == (2, 0)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(
            pool, "load_policy", lambda run_dir, **kw: pytest.fail("a finished cell must not load the policy")
        )
        again = evaluate_policy(expert_run, [TASK], rollouts=2, **kw)
    assert (again.executed_rollouts, again.reused_cells) == (0, 1)
    assert again.cells[0].rollouts == first.cells[0].rollouts
    more = evaluate_policy(expert_run, [TASK], rollouts=3, **kw)  # more rollouts: the cell grows
    assert (more.executed_rollouts, more.reused_cells) == (1, 0)
    assert more.cells[0].rollouts[:2] == first.cells[0].rollouts
    fewer = evaluate_policy(expert_run, [TASK], rollouts=1, **kw)
    assert (fewer.executed_rollouts, fewer.reused_cells) == (1, 0)  # fewer rollouts: recomputed
    more = evaluate_policy(expert_run, [TASK], rollouts=3, **kw)  # from the cell of 1: grown again
    assert more.executed_rollouts == 2
    cfg = json.loads((expert_run / "config.json").read_text())
    (expert_run / "config.json").write_text(
        json.dumps({**cfg, "note": "retrained"})
    )  # policy checksum changed
    changed = evaluate_policy(expert_run, [TASK], rollouts=3, **kw)
    assert changed.executed_rollouts == 3
    assert json.loads(cell_path(out, changed.cells[0].key).read_text())["params"]["rollouts"] == 3


def test_interrupted_evaluation_resumes_where_it_stopped(tmp_path, expert_run, monkeypatch):
    tasks = [TASK, "button-press-topdown-v3"]
    out = tmp_path / "out"

    class Crashing:
        def __init__(self):
            self.inner, self.resets = load_policy(expert_run), 0

        def reset(self):
            self.resets += 1
            if self.resets > 2:
                raise KeyboardInterrupt  # the "kill" arrives during the second task's first rollout
            self.inner.reset()

        def select_action(self, obs):
            return self.inner.select_action(obs)

    monkeypatch.setattr(pool, "load_policy", lambda run_dir, **kw: Crashing())
    with pytest.raises(KeyboardInterrupt):
        evaluate_policy(
            expert_run, tasks, out=out, rollouts=2, seeds=[0], videos=0, workers=1, progress=False
        )
    monkeypatch.undo()
    assert cell_path(out, CellKey("metaworld", TASK, None, 0, "expert")).is_file()
    resumed = evaluate_policy(
        expert_run, tasks, out=out, rollouts=2, seeds=[0], videos=0, workers=1, progress=False
    )
    assert (resumed.executed_rollouts, resumed.reused_cells) == (2, 1)
    assert [c.key.task for c in resumed.cells] == tasks
    assert [c.successes for c in resumed.cells] == [2, 2]


def test_process_pool_matches_in_process(tmp_path, expert_run):
    kw = dict(rollouts=2, seeds=[0, 1], videos=0, progress=False)
    pooled = evaluate_policy(expert_run, [TASK], out=tmp_path / "a", workers=2, **kw)
    inline = evaluate_policy(expert_run, [TASK], out=tmp_path / "b", workers=1, **kw)
    strip = [(r.env_seed, r.success, r.steps, r.instruction) for r in pooled.cells[0].rollouts]
    assert strip == [(r.env_seed, r.success, r.steps, r.instruction) for r in inline.cells[0].rollouts]
    assert {r.seed_index for r in pooled.cells[0].rollouts} == {0, 1}


def test_cli_interface_prints_the_success_rate(tmp_path, expert_run, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = main(
        [
            "eval",
            "metaworld",
            "--policy",
            str(expert_run),
            "--tasks",
            TASK,
            "--rollouts",
            "2",
            "--seeds",
            "0",
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert f"{TASK}" in out and "success rate 1.000 (2/2)" in out and "100.0%" in out
    assert len(list((tmp_path / "runs" / "eval" / "videos").rglob("*.mp4"))) == 2


def test_cli_reports_user_errors(tmp_path, expert_run, capsys):
    ev = ["eval", "metaworld", "--policy", str(expert_run)]
    assert main([*ev, "--tasks", "drawer-opn-v3", "--rollouts", "1"]) == 2
    assert "drawer-open-v3" in capsys.readouterr().err
    assert main(["eval", "metawrld", "--policy", str(expert_run)]) == 2
    assert "Did you mean 'metaworld'" in capsys.readouterr().err
    assert main([*ev, "--seeds", "0,x"]) == 2
    assert "'x'" in capsys.readouterr().err
    assert (
        main(["eval", "metaworld", "--policy", str(tmp_path / "missing"), "--tasks", "drawer-open-v3"]) == 2
    )
    assert "missing" in capsys.readouterr().err
    assert main(["eval", "--policy", str(expert_run), "--suite", "metaworld"]) == 2
    assert "positional" in capsys.readouterr().err


def test_random_policy_rollout_is_bounded(tmp_path):
    from raea.eval.reference import RandomPolicy
    from raea.eval.rollout import run_episode
    from raea.sim.metaworld import MetaWorldEnv

    with MetaWorldEnv(TASK, render=False) as env:
        ep = run_episode(RandomPolicy(seed=1), env, TASK, EVAL_SEED_BASE, "Open the drawer.", max_steps=25)
    assert (ep.success, ep.steps, ep.frames) == (False, 25, None)
    assert np.isfinite(ep.seconds)


def test_parse_seeds():
    from raea.eval.commands import parse_seeds

    assert parse_seeds("0") == (0,)
    assert parse_seeds("0,2, 5") == (0, 2, 5)
    assert parse_seeds("0-3,7") == (0, 1, 2, 3, 7)
    for bad in ("", "1,1", "-2", "a", "0-5000"):
        with pytest.raises(UserError):
            parse_seeds(bad)


def test_validation_rollouts_start_from_the_given_seeds(tmp_path, expert_run, random_run):
    seeds = validation_seeds("metaworld", TASK, 3)
    assert len(set(seeds)) == 3 and max(seeds) < EVAL_SEED_BASE
    assert seeds[0] == episode_seed(
        2, TASK, 0, 0, EVAL_SEED_BASE
    )  # the first held-out demo's start (--seed 2)
    got = rollout_from_seeds(expert_run, TASK, seeds)
    assert [r.env_seed for r in got] == seeds and all(r.success for r in got)
    assert [r.success for r in rollout_from_seeds(random_run, TASK, seeds[:1])] == [False]
    assert not any(tmp_path.rglob("cells"))  # validation writes nothing
    with pytest.raises(UserError, match="validation env seeds"):
        rollout_from_seeds(expert_run, TASK, [EVAL_SEED_BASE])  # an evaluation seed is refused


def test_cli_compares_the_first_policy_with_the_others_from_the_same_starts(
    tmp_path, expert_run, capsys, monkeypatch
):
    # the comparison pairs cells by (task, training seed): the random policy gets the expert's seed, 0
    random_run = make_run(tmp_path, "random0", {"policy_type": "random", "image_size": 64, "seed": 0})
    monkeypatch.chdir(tmp_path)
    argv = ["eval", "metaworld", "--policy", str(expert_run), "--policy", str(random_run), "--tasks", TASK]
    assert main([*argv, "--rollouts", "2", "--seeds", "0", "--videos", "0", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "expert against each other policy" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("- ") and "expert vs random" in ln)
    assert (
        "100.0%" in line and "0.0%" in line and "from the same 2 starts expert alone succeeded on 2" in line
    )


def test_the_return_over_the_first_steps_is_recorded_past_a_success(tmp_path, expert_run):
    """With return_steps the rollout steps on after the first success until then, summing the rewards;
    the success and its step are those of the first success, as without it."""
    kw = dict(out=tmp_path / "out", rollouts=2, seeds=[0], videos=0, workers=1, progress=False)
    plain = evaluate_policy(expert_run, [TASK], **kw).cells[0]
    long = evaluate_policy(expert_run, [TASK], return_steps=400, **kw).cells[0]
    assert long.params.return_steps == 400 and plain.params.return_steps is None
    for a, b in zip(plain.rollouts, long.rollouts, strict=True):
        assert (a.success, a.steps) == (b.success, b.steps) and a.steps < 400
        assert a.episode_return is None and b.episode_return is not None and b.episode_return > 0
    short = evaluate_policy(expert_run, [TASK], return_steps=1, **kw).cells[0]
    assert all(0 < r.episode_return < b.episode_return for r in short.rollouts)
