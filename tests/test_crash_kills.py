"""Crash tests: every long job survives SIGKILL at any moment (small scale; ``benchmarks/bench_crash.py``
runs the same harness with many more kills).

Each job (``raea collect``, ``raea bank build``, ``raea bank add``, ``raea train``) runs as a real CLI
process and is SIGKILLed at seeded moments found by polling its progress on disk (startup, an episode
or segment staged but not committed, just after a commit, between commits, while a checkpoint is
written, while the build or the run finishes), then rerun. After every kill the committed state is the
previous one or a newer one (dataset episodes are a prefix of the reference run's, bank counts never go
back and an add is all or nothing, checkpoints only advance), and a consumer either gets a verified
object equal to the reference's content or a ``UserError``. The rerun ends bit-identical to an
uninterrupted run made once in this module, and ``raea data verify`` / ``raea bank verify`` / loading
the run pass. ``collect`` runs the real simulator; ``bank`` and ``train`` run ``raea.cli.main`` with the
stand-in encoders of :mod:`crash_synth` (only the encoder factories differ from the installed command).
See :mod:`crash_synth` for the harness.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from crash_synth import (
    BankAddJob,
    BankBuildJob,
    CollectJob,
    Job,
    TrainJob,
    fake_encoder,
    run_job,
    seed_cache,
    temp_leftovers,
    write_dataset,
)
from raea.cli import main

DEFAULT_KILLS = {"collect": 3, "bank-build": 4, "bank-add": 4, "train": 4}
"""Kills per job in the default run (each chain of kills ends with one rerun to completion)."""
SLOW_KILLS = 8


@pytest.fixture(scope="module")
def area(tmp_path_factory: pytest.TempPathFactory):
    """A work folder and a raea cache (stamps, ONNX exports) shared by the test process and its children."""
    base = tmp_path_factory.mktemp("crash")
    cache = base / "raea-cache"
    seed_cache(cache)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAEA_CACHE", str(cache))
        yield base, cache


@pytest.fixture(scope="module")
def inputs(area) -> dict[str, Path]:
    base, _ = area
    return {
        "source": write_dataset(base / "in" / "bank-source", ["hammer-v3", "reach-v3"], 4, 40),
        "add": write_dataset(base / "in" / "add-source", ["button-press-v3"], 3, 40),
        "demos": write_dataset(base / "in" / "demos", ["drawer-open-v3"], 3, 30),
    }


@pytest.fixture(scope="module")
def build_job(area, inputs) -> BankBuildJob:
    base, cache = area
    job = BankBuildJob(base / "bank-build", True, cache, inputs["source"], commit_every=8)
    job.reference()
    return job


@pytest.fixture(scope="module")
def jobs(area, inputs, build_job) -> dict[str, Job]:
    """The four jobs, each with its uninterrupted reference run made lazily, once."""
    base, cache = area
    bank = build_job.base / "reference"
    made: dict[str, Job] = {"bank-build": build_job}

    class Lazy(dict):
        def __missing__(self, name: str) -> Job:
            if name == "collect":
                job: Job = CollectJob(base / "collect", False, cache, episodes=3)
            elif name == "bank-add":
                job = BankAddJob(base / "bank-add", True, cache, bank, inputs["add"])
            else:
                job = TrainJob(base / "train", True, cache, inputs["demos"], bank)
            job.reference()
            self[name] = job
            return job

    return Lazy(made)


@pytest.mark.parametrize("name", list(DEFAULT_KILLS))
def test_kills(jobs, name: str) -> None:
    result = run_job(jobs[name], DEFAULT_KILLS[name], seed=0)
    print(result.report())
    assert result.attempted == DEFAULT_KILLS[name], result.report()
    assert result.ok, result.report()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DEFAULT_KILLS))
def test_more_kills(jobs, name: str) -> None:
    result = run_job(jobs[name], SLOW_KILLS, seed=1)
    print(result.report())
    assert result.attempted == SLOW_KILLS, result.report()
    assert result.ok, result.report()


# ------------------------------------------------------------------------------ bugs found by the harness


def test_cli_resumes_an_interrupted_bank_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import raea.encoders
    from raea.bank import MemoryBank
    from raea.bank.manifest import read_manifest
    from raea.bank.writer import BankWriter

    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(raea.encoders, "load_encoders", lambda *a, **k: fake_encoder())
    monkeypatch.setattr(raea.encoders, "encoders_for", lambda identity=None, state_dim=None: fake_encoder())
    source = write_dataset(tmp_path / "ds", ["hammer-v3"], 2, 40)
    argv = ["bank", "build", "--source", str(source), "--out", str(tmp_path / "bank")]
    argv += ["--commit-every", "4", "--no-progress"]

    def killed(self: BankWriter, **kw: object) -> dict:
        raise KeyboardInterrupt("killed after the segments were committed")  # what SIGKILL leaves

    with monkeypatch.context() as m:
        m.setattr(BankWriter, "finish", killed)
        assert main(argv) == 130
    manifest = read_manifest(tmp_path / "bank")
    assert manifest["counts"]["segments"] > 0 and not manifest["complete"]  # committed, unfinished
    assert main(argv) == 0  # the rerun the error message asks for
    assert len(MemoryBank.open(tmp_path / "bank")) == manifest["counts"]["fragments"]


def test_bank_verify_passes_after_a_killed_add(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from raea.bank import BuildConfig, MemoryBank, add_episodes, build_bank, verify_bank
    from raea.bank.writer import BankWriter
    from raea.datasets import open_dataset

    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "cache"))
    first = write_dataset(tmp_path / "a", ["hammer-v3"], 2, 20)
    second = write_dataset(tmp_path / "b", ["reach-v3"], 2, 20)
    bank = tmp_path / "bank"
    build_bank(bank, [("a", open_dataset(first))], fake_encoder(), BuildConfig(fragment_length=4, stride=2))
    assert verify_bank(bank, progress=False) == []
    before = (bank / "manifest.json").read_bytes()

    def killed(self: BankWriter, **kw: object) -> dict:
        raise KeyboardInterrupt("killed after staging")  # the add's rows are written, its manifest is not

    with monkeypatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(BankWriter, "finish", killed)
        add_episodes(bank, [("b", open_dataset(second))], fake_encoder(), progress=False)
    assert (bank / "manifest.json").read_bytes() == before
    assert len(MemoryBank.open(bank)) == json.loads(before)["counts"]["fragments"]  # readers: as it was
    assert verify_bank(bank, progress=False) == []


def test_a_resumed_run_removes_the_temp_checkpoint_of_a_killed_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from raea.bank import BuildConfig, build_bank
    from raea.datasets import open_dataset
    from raea.train.commands import TrainCmd, run_training

    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "cache"))
    demos = write_dataset(tmp_path / "demos", ["drawer-open-v3"], 2, 12)
    bank = tmp_path / "bank"
    build_bank(bank, [("d", open_dataset(demos))], fake_encoder(), BuildConfig(fragment_length=4, stride=2))
    cmd = TrainCmd(
        demos=demos, out=tmp_path / "run", bank=bank, k=2, steps=2, batch_size=2, chunk=2, d_model=16,
        checkpoint_every=1, cache_dir=tmp_path / "features", threads=1, progress=False,
    )  # fmt: skip
    run_training(cmd, encoder=fake_encoder())
    # What SIGKILL during Trainer.save_checkpoint leaves (seen by test_kills[train]): a half-written folder.
    left = tmp_path / "run" / "checkpoints" / ".tmp-killed01"
    left.mkdir()
    (left / "model.safetensors").write_bytes(b"\0" * 100)
    run_training(cmd, encoder=fake_encoder())  # the rerun (resumes the finished run)
    assert not temp_leftovers(tmp_path / "run" / "checkpoints")
