"""``raea reproduce metaworld``: the paper's Meta-World experiment end to end (paper §4, Fig. 6, Tables 2-3).

collect target demos (10 / 25 per evaluated task) -> collect the bank's demos from the *other* tasks ->
build the policy memory bank -> train RAEA and every baseline for each training seed -> evaluate in the
simulator -> write a report folder (markdown tables, bar charts, ablations, videos).

Runs go in seed-major groups (every main method at training seed 0, then seed 1, ..., then the ablations);
each group is trained and evaluated in batches of runs, and the report is rewritten after each batch, so a
long run cut off midway still leaves a report of complete seeds (and of the group in progress, marked
so). Every stage is resumable and skips finished work: collection and bank builds resume by themselves, a
training run whose folder already holds a finished model is skipped, and finished evaluation cells are
reused. A run cut off by the end of a session continues where it stopped when the same command is rerun.

The work folder is large and not committed, so it can be lost (a new machine). The report folder therefore
keeps the run's record: every finished cell, copied into ``<report>/cells/`` after each batch of runs is
evaluated. A run whose cell is in the record (same protocol: rollouts, evaluation seeds, step limit, cameras,
image size) is not trained or evaluated again, and ``--report-only`` reads the record when the work folder
has no cell. Delete a cell from the record to redo its run.
"""

from __future__ import annotations

import difflib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import tyro

if TYPE_CHECKING:
    from raea.eval.cells import CellKey, CellResult

METHODS: dict[str, tuple[str, ...]] = {
    # method label -> the CLI arguments that train it (after the demos/out/seed arguments)
    "raea": ("train", "--bank", "{bank}"),
    "bc": ("train", "--k", "0"),
    "mlp": ("baseline", "mlp"),
    "vinn": ("baseline", "vinn"),
    # paper Table 3: what the retrieved policies carry
    "raea-no-proprio": ("train", "--bank", "{bank}", "--status", "no_proprio"),
    "raea-no-action-proprio": ("train", "--bank", "{bank}", "--status", "no_action_proprio"),
    # paper Table 2, the modalities Meta-World gives: which inputs form the retrieval query
    "raea-query-text": ("train", "--bank", "{bank}", "--query", "text"),
    "raea-query-image": ("train", "--bank", "{bank}", "--query", "image"),
    # ... and which modality carries the instruction (spoken by espeak-ng, heard by whisper)
    "raea-instr-text-audio": ("train", "--bank", "{bank}", "--instruction", "text+audio"),
    "raea-instr-audio": ("train", "--bank", "{bank}", "--instruction", "audio"),
    # ... and what the main branch observes besides the camera images (point clouds from the cameras' depth)
    "raea-obs-pointcloud": ("train", "--bank", "{bank}", "--observation", "image+pointcloud"),
    "raea-obs-video": ("train", "--bank", "{bank}", "--observation", "image+video"),
    # ... and the same observations without retrieval: does retrieval help once the policy sees more?
    "bc-obs-pointcloud": ("train", "--k", "0", "--observation", "image+pointcloud"),
    "bc-obs-video": ("train", "--k", "0", "--observation", "image+video"),
}
"""How each method is trained; ``{bank}`` is replaced by the bank folder."""

METHOD_NOTES: dict[str, str] = {
    "raea": "query: instruction + observation at the first frame, then observation (the paper's rule); "
    "instruction: text; observation: image",
    "raea-query-text": "query: the instruction at every step",
    "raea-query-image": "query: the observation at every step",
    "raea-instr-text-audio": "instruction: text + audio (espeak-ng speech heard by whisper tiny.en)",
    "raea-instr-audio": "instruction: audio only",
    "raea-obs-pointcloud": "observation: image + point cloud (fused from the cameras' depth; 3 depth-view tokens)",
    "raea-obs-video": "observation: image + video (pooled vectors of the 4 frames 4, 8, 12, 16 steps back)",
    "bc": "retrieval off; observation: image",
    "bc-obs-pointcloud": "retrieval off; observation: image + point cloud",
    "bc-obs-video": "retrieval off; observation: image + video",
    "raea-no-proprio": "retrieved fragments without proprioception",
    "raea-no-action-proprio": "retrieved fragments without actions and proprioception",
}
"""What each ablation changes against ``raea`` (the report's legend)."""

MAIN_METHODS = ("raea", "bc", "mlp", "vinn")
ABLATIONS = {
    "status": ("raea", "raea-no-proprio", "raea-no-action-proprio"),
    "modality": (
        "raea",
        "raea-query-text",
        "raea-query-image",
        "raea-instr-text-audio",
        "raea-instr-audio",
    ),
    "observation": (
        "raea",
        "bc",
        "raea-obs-pointcloud",
        "bc-obs-pointcloud",
        "raea-obs-video",
        "bc-obs-video",
    ),
}


@dataclass(frozen=True)
class Preset:
    """The size of one reproduction.

    Attributes:
        tasks: evaluated tasks (the bank never holds them).
        demos: target demonstrations per task, one training set each.
        train_seeds: training seeds per (task, demos, method).
        rollouts: evaluation rollouts per cell.
        bank_tasks: tasks whose demos fill the bank; ``()`` = every Meta-World task not evaluated.
        bank_episodes: demos per bank task.
        methods: methods trained and evaluated.
        ablations: ablation methods, trained at the smallest demo count only.
        ablation_seeds: how many of ``train_seeds`` the ablations use (0 = all).
        steps: training steps override (``None`` = each trainer's default).
        cameras: cameras the policies see.
        size: image size.
        max_steps: rollout step limit (Meta-World's is 500).
        train_args: extra arguments for every ``raea train`` call.
    """

    tasks: tuple[str, ...]
    demos: tuple[int, ...]
    train_seeds: tuple[int, ...]
    rollouts: int
    bank_tasks: tuple[str, ...]
    bank_episodes: int
    methods: tuple[str, ...]
    ablations: tuple[str, ...] = ()
    ablation_seeds: int = 0
    steps: int | None = None
    cameras: str = "corner,topview"
    size: int = 128
    max_steps: int = 500
    train_args: tuple[str, ...] = ()


PRESETS: dict[str, Preset] = {
    "quick": Preset(
        tasks=("drawer-open-v3",),
        demos=(10,),
        train_seeds=(0,),
        rollouts=10,
        bank_tasks=(
            "drawer-close-v3",
            "window-open-v3",
            "door-open-v3",
            "button-press-topdown-wall-v3",
            "faucet-open-v3",
            "reach-v3",
        ),
        bank_episodes=5,
        methods=("raea", "bc"),
        steps=1000,
    ),
    # the five suite tasks at 10 demos, one seed: a first answer to "does retrieval help?" in ~45 min
    "pilot": Preset(
        tasks=("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"),
        demos=(10,),
        train_seeds=(0,),
        rollouts=10,
        bank_tasks=(),
        bank_episodes=5,
        methods=("raea", "bc"),
        steps=1000,
    ),
    # the test suite's end-to-end run: every stage, as small as it gets
    "smoke": Preset(
        tasks=("drawer-open-v3",),
        demos=(2,),
        train_seeds=(0,),
        rollouts=2,
        bank_tasks=("drawer-close-v3",),
        bank_episodes=2,
        methods=("raea", "bc"),
        steps=4,
        cameras="corner",
        size=64,
        max_steps=40,
        train_args=("--threads", "1", "--batch-size", "8", "--checkpoint-every", "2"),
    ),
    "paper": Preset(
        tasks=("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"),
        demos=(10, 25),
        train_seeds=(0, 1, 2, 3, 4),
        rollouts=30,
        bank_tasks=(),
        bank_episodes=20,
        methods=MAIN_METHODS,
        # trained in this order, two methods per batch: the observation pairs (with and without retrieval)
        # first, as the comparison the first two seeds left most open
        ablations=(
            "raea-obs-pointcloud",
            "bc-obs-pointcloud",
            "raea-obs-video",
            "bc-obs-video",
            "raea-no-proprio",
            "raea-no-action-proprio",
            "raea-query-text",
            "raea-query-image",
            "raea-instr-text-audio",
        ),
        ablation_seeds=3,
    ),
}

DEMO_SEED = 0
"""Base collection seed of the target demos."""
BANK_SEED = 1
"""Base collection seed of the bank's demos (other tasks, so disjoint anyway; a different base keeps it obvious)."""


@dataclass(frozen=True)
class ReproduceConfig:
    """Reproduce the paper's Meta-World experiment end to end.

    Attributes:
        suite: benchmark (only ``metaworld`` here).
        preset: ``quick`` (one task, one seed, few rollouts), ``pilot`` (the five suite tasks, one seed),
            ``paper`` (the full protocol) or ``smoke`` (the test suite's tiny end-to-end run).
        work: folder for demos, the bank, runs and evaluation cells (large; not committed).
        report: folder for the report (markdown, plots, a few small videos) and the run's record of
            finished cells (``cells/``, small; committed with the report).
        steps: override the training steps of every method (smoke runs).
        rollouts: override rollouts per cell.
        seeds: override the training seeds, e.g. ``0,1,2``.
        demos: override the target demo counts, e.g. ``10``.
        tasks: override the evaluated tasks (comma-separated).
        methods: override the methods (comma-separated; see ``METHODS``).
        workers: processes for collection and rollouts.
        skip_ablations: do not train the ablation methods.
        train_threads: torch threads of every ``raea train`` (default: the trainer's, or 1 with
            ``train_workers`` > 1; 1 when sharing the cores).
        train_workers: training runs at a time, each in its own process (2 workers x 1 thread fill a 2-core
            machine: one run at 1 thread leaves a core idle, one run at 2 threads gains little).
        batch_runs: runs trained, then evaluated and recorded, together; an interruption loses at most
            one batch (10 = two methods on the paper's 5 tasks, which keeps 2 training workers busy).
        report_only: run nothing; rewrite the report from the evaluation cells in ``work``, else in the
            record (finished groups, and a group in progress as far as it got; give the options of the run
            that made them), e.g. after a change to the report.
    """

    suite: Literal["metaworld"] = "metaworld"
    preset: str = "quick"
    work: Path | None = None
    report: Path | None = None
    steps: int | None = None
    rollouts: int | None = None
    seeds: str | None = None
    demos: str | None = None
    tasks: str | None = None
    methods: str | None = None
    workers: int = 2
    skip_ablations: bool = False
    train_threads: int | None = None
    train_workers: int = 1
    batch_runs: int = 10
    report_only: bool = False

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            close = difflib.get_close_matches(self.preset, list(PRESETS), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown --preset {self.preset!r} (known: {', '.join(PRESETS)}){hint}")
        if self.train_workers < 1:
            raise ValueError(f"--train-workers must be >= 1, got {self.train_workers}")
        if self.batch_runs < 1:
            raise ValueError(f"--batch-runs must be >= 1, got {self.batch_runs}")
        for n in _split(self.demos):
            if not n.isdigit() or int(n) < 1:
                raise ValueError(f"--demos takes positive integers, e.g. 10,25; got {n!r} in {self.demos!r}")
        for m in _split(self.methods):
            if m not in METHODS:
                close = difflib.get_close_matches(m, list(METHODS), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(f"unknown method {m!r} in --methods (known: {', '.join(METHODS)}){hint}")

    def resolved(self) -> Preset:
        """The preset with this config's overrides applied."""
        p = PRESETS[self.preset]
        if self.tasks:
            from raea.sim.metaworld import resolve_tasks

            p = replace(p, tasks=tuple(resolve_tasks(self.tasks)))
        if self.seeds:
            p = replace(p, train_seeds=tuple(int(s) for s in _split(self.seeds)))
        if self.demos:
            p = replace(p, demos=tuple(int(n) for n in _split(self.demos)))
        if self.methods:
            p = replace(p, methods=tuple(_split(self.methods)))
        if self.skip_ablations:
            p = replace(p, ablations=())
        if self.rollouts is not None:
            p = replace(p, rollouts=self.rollouts)
        if self.steps is not None:
            p = replace(p, steps=self.steps)
        return p

    @property
    def work_dir(self) -> Path:
        return self.work or Path("out") / f"reproduce-{self.suite}-{self.preset}"

    @property
    def report_dir(self) -> Path:
        return self.report or Path("results") / f"{self.suite}-{self.preset}"


def _split(spec: str | None) -> list[str]:
    return [s.strip() for s in (spec or "").split(",") if s.strip()]


def _raea(args: Sequence[str]) -> None:
    """Runs one ``raea`` subcommand in this process; a non-zero status stops the reproduction."""
    from raea.cli import main

    print(f"\n[reproduce] raea {' '.join(args)}", file=sys.stderr, flush=True)
    status = main(list(args))
    if status != 0:
        raise RuntimeError(f"'raea {' '.join(args)}' exited with status {status}")


def bank_tasks(p: Preset) -> list[str]:
    """The bank's tasks: the preset's, or every Meta-World task not evaluated; never an evaluated one."""
    from raea.sim.metaworld import ALL_TASKS

    tasks = list(p.bank_tasks) or [t for t in ALL_TASKS if t not in p.tasks]
    leaked = sorted(set(tasks) & set(p.tasks))
    if leaked:
        raise ValueError(f"the bank would hold evaluated task(s) {leaked}: remove them from bank_tasks")
    return tasks


def needs_pointcloud(method: str) -> bool:
    """Whether ``method`` observes point clouds, so its demos must hold them."""
    args = METHODS[method]
    return "--observation" in args and "pointcloud" in args[args.index("--observation") + 1]


def demos_dir(work: Path, task: str, demos: int, method: str) -> Path:
    """The target demos ``method`` trains on: ``demos/<task>-<n>``, or ``...-pointcloud`` for point-cloud
    methods (the same episodes, same seeds, collected again with their point clouds)."""
    return work / "demos" / (f"{task}-{demos}" + ("-pointcloud" if needs_pointcloud(method) else ""))


def collect_stage(p: Preset, work: Path, workers: int) -> None:
    """Target demos per (task, demos) and the bank's demos; each collection resumes by itself."""
    common = ["--cameras", p.cameras, "--size", str(p.size), "--workers", str(workers)]
    counts = {n: set(p.methods) for n in p.demos}
    if p.ablations:
        counts[min(p.demos)] |= set(p.ablations)
    for task in p.tasks:
        for n, methods in counts.items():
            for cloud in sorted({needs_pointcloud(m) for m in methods}):
                out = demos_dir(work, task, n, "raea-obs-pointcloud" if cloud else "raea")
                _raea(
                    ["collect", "metaworld", "--tasks", task, "--episodes", str(n), "--out", str(out)]
                    + ["--seed", str(DEMO_SEED), *common, *(["--pointcloud"] if cloud else [])]
                )
    _raea(
        ["collect", "metaworld", "--tasks", ",".join(bank_tasks(p)), "--episodes", str(p.bank_episodes)]
        + ["--out", str(work / "bank-demos"), "--seed", str(BANK_SEED), *common]
    )
    _raea(["bank", "build", "--source", str(work / "bank-demos"), "--out", str(work / "bank")])


def run_dir(work: Path, method: str, task: str, demos: int, seed: int) -> Path:
    return work / "runs" / method / f"{task}-{demos}-seed{seed}"


DONE_MARKER = ".reproduce-done"
"""Written into a run folder once its training finished and it was labelled; a rerun skips it."""


@dataclass(frozen=True)
class Job:
    """One training run (method, task, demos, training seed) and its folder."""

    method: str
    task: str
    demos: int
    seed: int
    run: Path


def plan(p: Preset, work: Path) -> list[tuple[str, list[Job]]]:
    """The reproduction as groups of runs, in the order they are trained and evaluated.

    Seed-major: every main method at training seed 0 (each demo count), then seed 1, ...; the ablations
    follow, seed by seed (only the first ``ablation_seeds`` seeds, at the smallest demo count). Each group
    is trained, then evaluated in one process pool, then the report is rewritten, so a run cut off after
    any group leaves a report of complete, comparable seeds.
    """

    def jobs(methods: Sequence[str], n: int, seed: int) -> list[Job]:
        return [Job(m, t, n, seed, run_dir(work, m, t, n, seed)) for m in methods for t in p.tasks]

    groups = [(f"seed {s}, {n} demos", jobs(p.methods, n, s)) for s in p.train_seeds for n in p.demos]
    if p.ablations:
        seeds = p.train_seeds[: p.ablation_seeds] if p.ablation_seeds else p.train_seeds
        groups += [(f"ablations, seed {s}", jobs(p.ablations, min(p.demos), s)) for s in seeds]
    return groups


def train_job(p: Preset, work: Path, job: Job, threads: int | None) -> None:
    """Trains one run unless its folder is marked done."""
    if (job.run / DONE_MARKER).exists():
        return
    cmd = [a.format(bank=work / "bank") for a in METHODS[job.method]]
    cmd += ["--demos", str(demos_dir(work, job.task, job.demos, job.method)), "--out", str(job.run)]
    cmd += ["--seed", str(job.seed)]
    if p.steps is not None and job.method != "vinn":
        cmd += ["--steps", str(p.steps)]
    if cmd[0] == "train":
        cmd += list(p.train_args)
        if threads is not None:
            cmd += ["--threads", str(threads)]
    _raea(cmd)
    _label(job.run, job.method, job.demos, job.seed)
    (job.run / DONE_MARKER).write_text(time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))


def train_group(p: Preset, work: Path, jobs: Sequence[Job], threads: int | None, workers: int = 1) -> None:
    """Trains the group's runs that are not done; ``workers`` > 1 trains that many at once (spawned
    processes, ``threads`` defaulting to 1 each). A failed run stops the reproduction after the others end."""
    pending = [j for j in jobs if not (j.run / DONE_MARKER).exists()]
    if workers <= 1 or len(pending) <= 1:
        for job in pending:
            train_job(p, work, job, threads)
        return
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    # One BLAS / OpenMP thread per worker, set before the spawned interpreters import numpy: threaded
    # OpenBLAS busy-waits for its helper threads, and with more runnable threads than cores (worse under a
    # real-time scheduling policy) the first matrix product of a worker was seen spinning for 12 minutes.
    single = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    saved = {k: os.environ.get(k) for k in single}
    os.environ.update(single)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [
                pool.submit(train_job, p, work, job, 1 if threads is None else threads) for job in pending
            ]
            for future in futures:
                future.result()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _label(run: Path, method: str, demos: int, seed: int) -> None:
    """Records the method label, demo count and seed in the run's config.json (used as the eval cell key)."""
    from raea.eval.policies import write_run_config

    path = run / "config.json"
    cfg = json.loads(path.read_text())
    cfg.update(method=method, num_demos=demos, seed=seed)
    write_run_config(run, cfg)


def eval_group(p: Preset, work: Path, jobs: Sequence[Job], workers: int) -> list:
    """Evaluates every run of a group on its own task, in one process pool; finished cells are reused."""
    from raea.eval.rollout import evaluate_runs

    result = evaluate_runs(
        [(j.run, [j.task]) for j in jobs],
        out=work / "eval",
        rollouts=p.rollouts,
        seeds=(0,),
        videos=1,
        workers=workers,
        max_steps=p.max_steps,
    )
    return list(result.cells)


def _key(job: Job) -> CellKey:
    from raea.eval.cells import CellKey

    return CellKey("metaworld", job.task, job.demos, job.seed, job.method)


def finished_cells(p: Preset, work: Path, jobs: Sequence[Job]) -> list[CellResult]:
    """The stored evaluation cells of ``jobs`` that this preset's evaluation would reuse as they are.

    A cell counts when its key is a job's, it came from that job's run folder, and it was evaluated with
    the preset's rollouts, evaluation seeds and step limit; any other stored cell is ignored.
    """
    from raea.eval.cells import load_cells

    wanted = {_key(j): j.run.resolve() for j in jobs}
    return [
        c
        for c in load_cells(work / "eval")
        if wanted.get(c.key) == Path(c.policy).resolve()
        and (c.params.rollouts, c.params.seeds, c.params.max_steps) == (p.rollouts, (0,), p.max_steps)
    ]


def record_cells(report_dir: Path, cells: Sequence[CellResult]) -> None:
    """Copies finished cells into the run's record, ``<report_dir>/cells/`` (committed with the report)."""
    from raea.eval.cells import save_cell

    for cell in cells:
        save_cell(report_dir, cell)


def recorded_cells(p: Preset, report_dir: Path, jobs: Sequence[Job]) -> dict[Job, CellResult]:
    """The record's cells of ``jobs`` (job -> cell) evaluated with this preset's protocol: its rollouts,
    evaluation seeds, step limit, cameras and image size. The run folder that made a cell may be gone."""
    from raea.eval.cells import load_cells

    protocol = (p.rollouts, (0,), p.max_steps, tuple(_split(p.cameras)), p.size)
    stored = {
        c.key: c
        for c in load_cells(report_dir)
        if (c.params.rollouts, c.params.seeds, c.params.max_steps, c.params.cameras, c.params.image_size)
        == protocol
    }
    return {j: stored[_key(j)] for j in jobs if _key(j) in stored}


def _group_cells(p: Preset, work: Path, report_dir: Path, jobs: Sequence[Job]) -> list[CellResult]:
    """The finished cells of ``jobs``: the work folder's, else the record's."""
    found = finished_cells(p, work, jobs)
    have = {c.key for c in found}
    return found + list(recorded_cells(p, report_dir, [j for j in jobs if _key(j) not in have]).values())


def _in_progress(label: str, finished: int, runs: int) -> str:
    """How the report names a group in progress."""
    return f"{label}, {finished} of {runs} runs"


def _report_only(p: Preset, work: Path, report_dir: Path) -> int:
    """Rewrites the report as the run wrote it last: finished groups, and a group in progress as far as it got."""
    from raea.eval.report import write_report

    groups = plan(p, work)
    cells, done, left, partial = [], [], [], []
    for label, jobs in groups:
        found = _group_cells(p, work, report_dir, jobs)
        cells += found
        if len(found) == len(jobs):
            done.append(label)
        else:
            left.append(label)
            partial += [_in_progress(label, len(found), len(jobs))] if found else []
    if not cells:
        raise ValueError(
            f"--report-only: no group of this preset is finished or started in {work / 'eval'} "
            f"or in the record {report_dir / 'cells'}; run the reproduction first"
        )
    report = write_report(
        cells,
        p,
        work=work,
        out=report_dir,
        main_methods=p.methods,
        ablations=ABLATIONS,
        notes=METHOD_NOTES,
        progress={"groups_done": done, "groups_left": left, "partial": partial},
    )
    print(report.read_text())
    print(f"[reproduce] report from {len(cells)} finished cells: {report}", file=sys.stderr)
    return 0


def run(cfg: ReproduceConfig) -> int:
    """Runs every stage of the reproduction, rewriting the report after each group; prints the main table."""
    from raea.eval.report import write_report

    p = cfg.resolved()
    work = cfg.work_dir
    if cfg.report_only:
        return _report_only(p, work, cfg.report_dir)
    work.mkdir(parents=True, exist_ok=True)
    (work / "preset.json").write_text(json.dumps(asdict(p), indent=2))
    t0 = time.time()
    groups = plan(p, work)
    # runs in the record are not redone, unless their run folder is here and finished (then re-evaluated,
    # which reuses the work folder's cell, and recorded again)
    recorded = recorded_cells(
        p, cfg.report_dir, [j for _, jobs in groups for j in jobs if not (j.run / DONE_MARKER).exists()]
    )
    if recorded:
        print(
            f"[reproduce] {len(recorded)} runs have their cell in the record {cfg.report_dir / 'cells'}: "
            "not trained or evaluated again",
            file=sys.stderr,
        )
    if any(j not in recorded for _, jobs in groups for j in jobs):
        collect_stage(p, work, cfg.workers)
    labels = [g for g, _ in groups]

    def write(cells: list, finished: int, partial: list[str] | None = None) -> Path:
        progress = {"groups_done": labels[:finished], "groups_left": labels[finished:]}
        if partial:
            progress["partial"] = partial
        return write_report(
            cells,
            p,
            work=work,
            out=cfg.report_dir,
            main_methods=p.methods,
            ablations=ABLATIONS,
            notes=METHOD_NOTES,
            progress=progress,
        )

    cells: list = []
    report = cfg.report_dir / "report.md"
    for i, (label, jobs) in enumerate(groups):
        print(f"\n[reproduce] group {i + 1}/{len(groups)}: {label} ({len(jobs)} runs)", file=sys.stderr)
        group = [recorded[j] for j in jobs if j in recorded]
        todo = [j for j in jobs if j not in recorded]
        for start in range(0, len(todo), cfg.batch_runs):
            batch = todo[start : start + cfg.batch_runs]
            train_group(p, work, batch, cfg.train_threads, cfg.train_workers)
            done = eval_group(p, work, batch, cfg.workers)
            record_cells(cfg.report_dir, done)
            group += done
            if len(group) < len(jobs):  # the report shows a group in progress as far as it has got
                write(cells + group, i, [_in_progress(label, len(group), len(jobs))])
        cells += group
        report = write(cells, i + 1)
    print(report.read_text())
    print(f"[reproduce] finished in {(time.time() - t0) / 60:.1f} min; report: {report}", file=sys.stderr)
    return 0


def cli(argv: list[str], prog: str) -> int:
    """``raea reproduce metaworld [--preset quick|paper] ...``."""
    if argv and argv[0] == "metaworld":
        argv = argv[1:]
    elif argv and not argv[0].startswith("-"):
        print(f"{prog}: unknown suite {argv[0]!r}; known: metaworld", file=sys.stderr)
        return 2
    try:
        cfg = tyro.cli(ReproduceConfig, args=argv, prog=f"{prog} metaworld")
        return run(cfg)
    except (ValueError, RuntimeError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
