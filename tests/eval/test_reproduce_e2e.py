"""The whole loop inside the default test run: collect -> bank -> train a few steps -> eval 2 rollouts -> report.

Runs ``raea reproduce metaworld --preset smoke`` (real simulator, real encoders, real bank and training) and
then runs it again to check that nothing finished is redone.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from raea.cli import main
from raea.errors import UserError
from raea.eval.cells import load_cells
from raea.eval.reproduce import ReproduceCmd
from raea.eval.reproduce.presets import PRESETS
from raea.eval.reproduce.record import recorded_cells
from raea.eval.reproduce.stages import DONE_MARKER, plan, resolve


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    work, report = root / "work", root / "report"
    args = ["reproduce", "metaworld", "--preset", "smoke", "--work", str(work), "--report", str(report)]
    args += ["--workers", "1", "--train-workers", "2"]  # two training processes: the pool path, for real
    assert main(args) == 0
    return work, report, args


def test_end_to_end_writes_a_report_with_both_methods(smoke):
    work, report, _ = smoke
    text = (report / "report.md").read_text()
    assert "| raea |" in text and "| bc |" in text
    assert "Does retrieval help here?" in text
    rows = json.loads((report / "summary.json").read_text())
    assert {r["method"] for r in rows} == {"raea", "bc"}
    assert all(r["rollouts"] == 2 for r in rows)
    assert (report / "metaworld_2demos.png").stat().st_size > 1000
    manifest = json.loads((work / "bank" / "manifest.json").read_text())
    assert "drawer-open-v3" not in manifest["tasks"]
    # the run's record, kept with the report: one cell per run
    assert sorted(p.name for p in (report / "cells").rglob("*.json")) == [
        "bc__demos-2__seed-0.json",
        "raea__demos-2__seed-0.json",
    ]
    # a record cell is a byte-for-byte copy of the work folder's, down to when the cell finished
    for path in (report / "cells").rglob("*.json"):
        assert path.read_bytes() == (work / "eval" / path.relative_to(report)).read_bytes()


def test_a_lost_work_folder_is_not_redone_when_the_record_has_its_cells(smoke, tmp_path, capsys):
    """A new machine without the (uncommitted) work folder: the committed record stands in for it."""
    import shutil

    _, report, args = smoke
    kept = tmp_path / "report"
    shutil.copytree(report, kept)
    lost = tmp_path / "work-lost"
    new = [*args[: args.index("--work")], "--work", str(lost), "--report", str(kept)]
    new += args[args.index("--report") + 2 :]
    assert main(new) == 0
    err = capsys.readouterr().err
    assert "2 runs have their cell in the record" in err
    assert "[reproduce] raea " not in err  # nothing collected, trained or evaluated
    assert not (lost / "runs").exists()
    text = (kept / "report.md").read_text()
    assert "| raea |" in text and "| bc |" in text
    assert main([*new, "--report-only"]) == 0
    assert "report from 2 finished cells" in capsys.readouterr().err
    # without one of its cells the group is in progress: the report shows the cell it has, and says so
    next((kept / "cells").rglob("bc__*.json")).unlink()
    assert main([*new, "--report-only"]) == 0
    text = (kept / "report.md").read_text()
    assert "In progress: seed 0, 2 demos, 1 of 2 runs" in text and "| raea |" in text


def test_the_record_counts_only_cells_of_the_same_protocol(smoke):
    from dataclasses import replace

    work, report, _ = smoke
    p = resolve("metaworld", PRESETS["smoke"])
    jobs = [j for _, group in plan(p, work) for j in group]
    assert {j.method for j in recorded_cells(p, report, jobs)} == {"raea", "bc"}
    for other in (
        replace(p, rollouts=3),
        replace(p, max_steps=41),
        replace(p, size=32),
        replace(p, cameras=("topview",)),
    ):
        assert recorded_cells(other, report, jobs) == {}


def test_runs_are_trained_evaluated_and_recorded_in_batches(tmp_path, monkeypatch):
    import raea.eval.reproduce as reproduce

    calls: list[tuple[str, list[str]]] = []
    monkeypatch.setattr(reproduce, "collect_stage", lambda *a: calls.append(("collect", [])))
    monkeypatch.setattr(
        reproduce, "train_group", lambda p, w, jobs, *a: calls.append(("train", [j.method for j in jobs]))
    )

    def evaluate(p, w, jobs, workers):
        calls.append(("eval", [j.method for j in jobs]))
        return [f"cell of {j.method}" for j in jobs]

    monkeypatch.setattr(reproduce, "eval_group", evaluate)
    monkeypatch.setattr(reproduce, "record_cells", lambda out, cells: calls.append(("record", [])))
    report = tmp_path / "report.md"
    report.write_text("report")
    progress: list[dict] = []

    def write(r, cmd, cells, prog):
        progress.append(prog)
        return report

    monkeypatch.setattr(reproduce, "_write_report", write)
    cfg = ReproduceCmd("metaworld", preset="smoke", work=tmp_path / "w", report=tmp_path / "r", batch_runs=1)
    assert reproduce.reproduce(cfg) == 0
    assert calls == [
        ("collect", []),
        ("train", ["raea"]),
        ("eval", ["raea"]),
        ("record", []),
        ("train", ["bc"]),
        ("eval", ["bc"]),
        ("record", []),
    ]
    # after the first batch the report shows the group in progress; after the last, the finished group
    group = "seed 0, 2 demos"
    assert progress == [
        {"groups_done": [], "groups_left": [group], "partial": [f"{group}, 1 of 2 runs"]},
        {"groups_done": [group], "groups_left": []},
    ]


def test_rerun_skips_finished_work(smoke, capsys):
    work, _, args = smoke
    before = {p: p.stat().st_mtime_ns for p in (work / "eval" / "cells").rglob("*.json")}
    runs = sorted((work / "runs").glob("*/*"))
    assert runs and all((r / DONE_MARKER).exists() for r in runs)
    assert main(args) == 0
    after = {p: p.stat().st_mtime_ns for p in (work / "eval" / "cells").rglob("*.json")}
    assert before == after  # no cell recomputed
    assert "[reproduce] train" not in capsys.readouterr().err
    assert len([c for c in load_cells(work / "eval") if c.key.method in ("raea", "bc")]) == 2


def test_report_only_rewrites_the_report_from_finished_cells_and_runs_nothing(smoke, capsys):
    work, report, args = smoke
    (report / "report.md").unlink()
    cells_before = sorted((work / "eval" / "cells").rglob("*.json"))
    assert main([*args, "--report-only"]) == 0
    err = capsys.readouterr().err
    assert "| raea |" in (report / "report.md").read_text()
    assert "[reproduce] train" not in err and "report from 2 finished cells" in err
    assert sorted((work / "eval" / "cells").rglob("*.json")) == cells_before
    # cells evaluated with other rollouts are not this preset's: nothing to report, and it says so
    assert main([*args, "--report-only", "--rollouts", "5"]) == 2
    assert "no group of this preset is finished" in capsys.readouterr().err


def test_bank_never_holds_an_evaluated_task():
    with pytest.raises(UserError, match="drawer-close-v3"):
        resolve("metaworld", PRESETS["smoke"], tasks="drawer-close-v3")  # the smoke bank's task
    paper = resolve("metaworld", PRESETS["paper"])
    assert not set(paper.bank_tasks) & set(paper.tasks) and len(paper.bank_tasks) == 45


def test_unknown_preset_and_method_are_refused():
    with pytest.raises(UserError, match="Did you mean 'quick'"):
        ReproduceCmd("metaworld", preset="quik")
    with pytest.raises(UserError, match="Did you mean 'raea'"):
        ReproduceCmd("metaworld", methods="rae")
    with pytest.raises(UserError, match="'ten'"):
        ReproduceCmd("metaworld", demos="10,ten")
    with pytest.raises(UserError, match="--batch-runs"):
        ReproduceCmd("metaworld", batch_runs=0)
    with pytest.raises(UserError, match="Did you mean 'metaworld'"):
        ReproduceCmd("metawrld")
    assert ReproduceCmd("metaworld", preset="paper", demos="10").resolved().demos == (10,)


def test_paper_plan_is_seed_major_then_ablations(tmp_path):
    paper = resolve("metaworld", PRESETS["paper"])
    groups = plan(paper, tmp_path)
    labels = [g for g, _ in groups]
    assert labels[:3] == ["seed 0, 10 demos", "seed 0, 25 demos", "seed 1, 10 demos"]
    assert labels[-3:] == ["ablations, seed 0", "ablations, seed 1", "ablations, seed 2"]
    assert len(groups) == 5 * 2 + 3
    first = groups[0][1]
    assert {j.method for j in first} == {"raea", "bc", "mlp", "vinn"} and len(first) == 20
    assert all(j.demos == 10 and j.seed == 0 for j in first)
    ablation = groups[-1][1]
    assert {j.demos for j in ablation} == {10} and len(ablation) == 5 * len(paper.ablations)


def test_point_cloud_methods_get_point_cloud_demos(tmp_path, monkeypatch):
    """Only the demo count the point-cloud ablation trains at is collected again, with point clouds."""
    import raea.bank.commands
    import raea.sim.collect
    import raea.train.commands
    from raea.eval.reproduce import stages
    from raea.eval.reproduce.presets import METHODS

    collected: list = []
    monkeypatch.setattr(raea.sim.collect, "run_collect", lambda cmd: collected.append(cmd) or 0)
    monkeypatch.setattr(raea.bank.commands, "BuildCmd", lambda **kw: kw)
    monkeypatch.setattr(raea.bank.commands, "run_build", lambda cmd: 0)
    r = resolve("metaworld", PRESETS["paper"], tasks="hammer-v3")
    stages.collect_stage(r, tmp_path, workers=2)
    outs = [c.out for c in collected if c.tasks == "hammer-v3"]
    assert outs == [
        tmp_path / "demos" / d for d in ("hammer-v3-10", "hammer-v3-10-pointcloud", "hammer-v3-25")
    ]
    cloud = [c for c in collected if c.pointcloud]
    assert len(cloud) == 1 and cloud[0].seed == r.spec.seed_bases.demos
    assert METHODS["raea-obs-pointcloud"].pointcloud and not METHODS["raea-obs-video"].pointcloud
    trained: list = []
    monkeypatch.setattr(raea.train.commands, "run_training", lambda cmd: trained.append(cmd))
    monkeypatch.setattr(stages, "_label", lambda *a: None)
    job = stages.Job("raea-obs-pointcloud", "hammer-v3", 10, 0, tmp_path / "run")
    job.run.mkdir()
    (tmp_path / "demos" / "hammer-v3-10-pointcloud").mkdir(parents=True)  # collection was skipped above
    (tmp_path / "bank").mkdir()
    stages.train_job(r, tmp_path, job, threads=1)
    assert trained[-1].demos == tmp_path / "demos" / "hammer-v3-10-pointcloud"
    assert trained[-1].observation == "image+pointcloud" and trained[-1].bank == tmp_path / "bank"


def test_point_cloud_and_video_observations_end_to_end(smoke):
    """The Table 2 observation rows through the real loop: point-cloud demos, training, rollouts with clouds."""
    work, _, args = smoke
    report = work.parent / "report-observation"
    extra = ["--methods", "raea-obs-pointcloud,raea-obs-video", "--report", str(report)]
    assert main(args + extra) == 0
    assert (work / "demos" / "drawer-open-v3-2-pointcloud" / "meta" / "info.json").is_file()
    cfg = json.loads(
        (work / "runs" / "raea-obs-pointcloud" / "drawer-open-v3-2-seed0" / "config.json").read_text()
    )
    assert cfg["pointcloud_points"] == 1024 and cfg["generator"]["use_pointcloud"]
    rows = json.loads((report / "summary.json").read_text())
    assert {r["method"] for r in rows} == {"raea-obs-pointcloud", "raea-obs-video"}
    assert all(r["rollouts"] == 2 for r in rows)
    assert (
        "| raea-obs-pointcloud |" in (report / "report.md").read_text()
    )  # main table (they are its methods)


def test_training_workers_start_with_one_blas_thread(tmp_path, monkeypatch):
    """Spawned training workers inherit OMP/OpenBLAS = 1 thread (threaded BLAS spins when oversubscribed)."""
    import concurrent.futures
    import os

    from raea.eval.reproduce import stages

    seen: list[dict] = []

    class InlinePool:
        def __init__(self, max_workers, mp_context):
            seen.append({k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")})

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, *args):
            future = concurrent.futures.Future()
            future.set_result(fn(*args))
            return future

    monkeypatch.setattr(stages, "ProcessPoolExecutor", InlinePool)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    trained: list[str] = []
    monkeypatch.setattr(stages, "train_job", lambda p, work, job, threads: trained.append(job.task))
    jobs = [stages.Job("bc", t, 2, 0, tmp_path / t) for t in ("a", "b")]
    stages.train_group(resolve("metaworld", PRESETS["smoke"]), tmp_path, jobs, threads=None, workers=2)
    assert trained == ["a", "b"]
    assert seen == [{"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}]
    assert os.environ["OMP_NUM_THREADS"] == "2" and "OPENBLAS_NUM_THREADS" not in os.environ  # restored


def test_a_suite_whose_every_task_is_evaluated_gets_a_bank_per_task_and_one_of_every_robot(
    tmp_path, monkeypatch
):
    """Franka Kitchen's five tasks are all evaluated: each task's bank holds the other four (never
    itself); ``raea-all-robots`` adds every Meta-World task, seen by as many cameras at the same size."""
    import raea.bank.commands
    import raea.sim.collect
    import raea.train.commands
    from raea.eval.reproduce import stages

    collected: list = []
    built: list = []
    monkeypatch.setattr(raea.sim.collect, "run_collect", lambda cmd: collected.append(cmd) or 0)
    monkeypatch.setattr(raea.bank.commands, "BuildCmd", lambda **kw: kw)
    monkeypatch.setattr(raea.bank.commands, "run_build", built.append)
    r = resolve("kitchen", PRESETS["pilot"], methods=("raea", "raea-all-robots", "bc"))
    assert r.leave_one_out and set(r.tasks) == set(r.bank_tasks) and r.robot_suites == ("metaworld",)
    stages.collect_stage(r, tmp_path, workers=2)
    robot = [c for c in collected if c.suite == "metaworld"]
    assert len(robot) == 1 and robot[0].tasks == "all" and robot[0].size == r.size
    assert robot[0].cameras == "corner,topview" and robot[0].episodes == r.bank_episodes
    banks = {b["out"]: b["source"] for b in built}
    assert len(banks) == 2 * len(r.tasks)
    for task in r.tasks:
        own = banks[r.bank_dir(tmp_path, task)]
        assert len(own) == 4 and tmp_path / "bank-demos-by-task" / task not in own
        assert banks[r.bank_dir(tmp_path, task, robots=True)] == (*own, tmp_path / "bank-demos-metaworld")
    trained: list = []
    monkeypatch.setattr(raea.train.commands, "TrainCmd", lambda **kw: SimpleNamespace(**kw))
    monkeypatch.setattr(raea.train.commands, "run_training", trained.append)
    monkeypatch.setattr(stages, "_label", lambda *a: None)
    for method in ("raea", "raea-all-robots", "bc"):
        job = stages.Job(method, "microwave", 10, 0, tmp_path / method)
        job.run.mkdir()
        stages.train_job(r, tmp_path, job, threads=1)
    assert [t.bank for t in trained] == [
        tmp_path / "banks" / "bank-without-microwave",
        tmp_path / "banks" / "bank-robots-without-microwave",
        None,
    ]
    # Meta-World keeps one shared bank of its 45 other tasks; with no other robot registered, the
    # cross-robot method is refused by name
    assert not resolve("metaworld", PRESETS["paper"]).leave_one_out
    monkeypatch.setattr(stages, "suite_names", lambda: ["kitchen"])
    with pytest.raises(UserError, match="raea-all-robots retrieves from other robots"):
        resolve("kitchen", PRESETS["pilot"], methods=("raea-all-robots",))


def test_a_work_folder_is_not_resumed_with_another_set_of_robots(tmp_path):
    """The other robots are the registered simulators installed here; ManiSkill's own environment has
    one more, so a work folder started in one environment is refused by the other, by name."""
    from raea.eval.reproduce import _check_robots

    (tmp_path / "preset.json").write_text(json.dumps({"robot_suites": ["metaworld"]}))
    _check_robots(tmp_path, SimpleNamespace(robot_suites=("metaworld",)))
    _check_robots(tmp_path, SimpleNamespace(robot_suites=()))  # no cross-robot method: nothing to check
    with pytest.raises(
        UserError, match="hold metaworld, but this environment's other robots are metaworld, maniskill"
    ):
        _check_robots(tmp_path, SimpleNamespace(robot_suites=("metaworld", "maniskill")))
