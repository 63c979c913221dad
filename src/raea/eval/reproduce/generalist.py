"""``raea reproduce metaworld-generalist``: one policy trained across many tasks, then given a new task's
demonstrations in its memory, against per-task behaviour cloning on the same few demos.

The protocol (REGENT's split of Meta-World): a generalist generator is trained across the 45 training
tasks, each sample retrieving fragments of its own task's other episodes; the same network with
retrieval off is the multi-task BC baseline. For each held-out task (REGENT's five, never in the
training data) and each N, the task's N demos are added to a copy of the training bank (``bank add``),
then every method rolls out from the same starts:

- ``gen``: the generalist, the N demos in its memory, zero gradient steps, retrieving from the task's
  memory (task filter); ``gen-instr``: the same, the task inferred from the instruction (instruction
  similarity); ``gen-anchor``: ``gen`` with REGENT's output anchoring at inference only;
  ``gen-interp``: a generalist trained with that interpolation in its output (the loss on the mix);
  ``gen-blind``: a generalist that must read its memory (no image or instruction of its own; fragments
  without their instruction and observation vectors), ``gen-rel``: the same, each fragment showing its
  observation minus the current one, and ``gen-few``: ``gen-rel`` trained with a memory of 1-5 demos per
  episode, as small as a new task's (``gen-few-interp``: with the interpolation trained in);
- ``gen-ft``: the generalist briefly fine-tuned on the N demos; ``gen-ft-anchor``: that run (its weights
  copied) anchored at inference;
- ``mtbc``: multi-task BC, zero-shot (it never saw the demos; evaluated once, N = 0); ``mtbc-ft``:
  fine-tuned on the N demos (``mtbc-state``, ``mtbc-state-ft``: the same on the state view;
  ``mtbc-state-long``, ``-long-ft``: trained the preset's ``long_steps`` whatever ``--gen-steps`` says;
  ``mtbc-state-wide``, ``-wide-ft``: trained on ``wide_episodes`` demos a training task;
  ``mtbc-state-ft-long``: fine-tuned as long as per-task BC trains; ``mtbc-state-ft-rehearse``: the
  fine-tune rehearsing the network's training demos, half of every batch);
- ``bc``: per-task BC on the N demos (the retrieval-off network of ``raea reproduce``); ``raea``:
  per-task RAEA retrieving from the training tasks' bank (the paper's rule);
- ``play``: retrieve-and-play, the nearest fragment of the task's memory played (deterministic: one seed);
- the ``-state`` methods: the same on the simulator state in place of the cameras (REGENT's input), with
  a bank of the state view; ``gen-state`` sees REGENT's inputs, ``gen-state-ft`` is it fine-tuned,
  ``gen-state-ft-long`` the same for as many steps as per-task BC trains, and the ``-anchor`` methods are
  those runs (their weights copied) anchored at inference; ``bc-state-anchor``, ``mtbc-state-ft-anchor``,
  ``mtbc-state-long-ft-anchor`` and ``mtbc-state-wide-ft-anchor`` anchor retrieval-off networks to the
  task's memory (the control: anchoring without a network that reads the memory).

Settings are chosen on training-task validation (``--val-demos`` of the generalist, and tasks left out of
it), never on the evaluation starts. Every stage resumes and skips finished work; runs go seed-major
(every method at training seed 0, then 1, ...), and the report is rewritten after each seed, from the
evaluation cells; their record is kept with the report.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from raea.errors import UserError, suggest
from raea.eval.reproduce.generalist_presets import (
    ANCHORED,
    BLIND,
    FEW,
    KIND,
    METHODS,
    MULTITASK_BC,
    RELATIVE,
    SEES_STATE,
    STATE,
    GeneralistPreset,
    fine_tune_options,
    on_state,
)
from raea.sim.base import SuiteSpec, get_suite

DONE = ".done"
WIDE = "train-wide"
"""The ``-wide`` network's training set under ``WORK/demos``: ``wide_episodes`` demos of each training task,
the training set's own ``train_episodes`` first (the same episode seeds: episode ``j`` of a task is the
same run in both)."""
FINE_TUNED = (
    "gen-ft",
    "gen-state-ft",
    "gen-state-ft-long",
    "mtbc-ft",
    "mtbc-state-ft",
    "mtbc-state-ft-long",
    "mtbc-state-ft-rehearse",
    "mtbc-state-long-ft",
    "mtbc-state-wide-ft",
    *MULTITASK_BC,
)
"""The methods that start from a generalist network and train it on the N demos (the zero-shot
:data:`MULTITASK_BC` methods: zero steps, no memory)."""


@dataclass(frozen=True)
class Job:
    """One policy run: a method on a held-out task with N demos (0 for zero-shot MT-BC), a seed."""

    method: str
    task: str
    demos: int
    seed: int
    run: Path


@dataclass(frozen=True)
class Generalist:
    """A resolved comparison: the preset on a suite, with the work folder's layout."""

    suite: str
    preset: GeneralistPreset
    work: Path
    workers: int = 2

    @property
    def spec(self) -> SuiteSpec:
        return get_suite(self.suite)

    @property
    def train_tasks(self) -> tuple[str, ...]:
        return tuple(self.spec.resolve_tasks(self.preset.train_tasks))

    @property
    def heldout(self) -> tuple[str, ...]:
        return tuple(self.spec.resolve_tasks(self.preset.heldout_tasks))

    def demos_dir(self, task: str, n: int) -> Path:
        return self.work / "demos" / f"{task}-{n}"

    def bank(self, n: int | None = None, state: bool = False) -> Path:
        """The training tasks' bank, or (``n``) its copy holding the held-out tasks' ``n`` demos too; with
        ``state``, the same of the state view (``--cameras state``)."""
        name = "train-state" if state else "train"
        return self.work / "banks" / (name if n is None else f"{name}+heldout-{n}")

    @property
    def views(self) -> tuple[bool, ...]:
        """The banks the methods need: of the cameras (``False``), of the state view (``True``)."""
        return tuple(s for s in (False, True) if any(on_state(m) == s for m in self.preset.methods))

    def generalist(self, kind: str, seed: int) -> Path:
        return self.work / kind / f"seed{seed}"

    def job(self, method: str, task: str, demos: int, seed: int) -> Job:
        return Job(method, task, demos, seed, self.work / "runs" / method / f"{task}-{demos}-seed{seed}")

    def jobs(self, seed: int) -> list[Job]:
        """Every run of training seed ``seed``, N-major."""
        out = []
        for n in self.preset.demos:
            for m in self.preset.methods:
                if m in MULTITASK_BC or (m.startswith("play") and seed != self.preset.train_seeds[0]):
                    continue
                out += [self.job(m, t, n, seed) for t in self.heldout]
        for m in (m for m in MULTITASK_BC if m in self.preset.methods):
            out += [self.job(m, t, 0, seed) for t in self.heldout]
        return out


def _log(message: str) -> None:
    print(f"\n[generalist] {message}", file=sys.stderr, flush=True)


def collect(g: Generalist) -> None:
    """The training tasks' demos and validation demos, each held-out task's N demos, and (for the
    ``-wide`` network) the wide training set (resumable)."""
    spec, p = g.spec, g.preset
    todo = [
        (",".join(g.train_tasks), g.work / "demos" / "train", p.train_episodes, spec.seed_bases.bank),
        (",".join(g.train_tasks), g.work / "demos" / "val", p.val_episodes, spec.seed_bases.validation),
    ]
    todo += [(t, g.demos_dir(t, n), n, spec.seed_bases.demos) for t in g.heldout for n in p.demos]
    for tasks, out, episodes, seed in todo:
        _collect_into(g, tasks, out, episodes, seed)
    if any(KIND.get(m) == "mtbc-state-wide" for m in p.methods):
        wide = g.work / "demos" / WIDE
        if not wide.exists():  # its first train_episodes a task are the training set's: copied, not run again
            tmp = wide.with_name(wide.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(g.work / "demos" / "train", tmp)
            tmp.rename(wide)
        _collect_into(g, ",".join(g.train_tasks), wide, p.wide_episodes, spec.seed_bases.bank)


def _collect_into(g: Generalist, tasks: str, out: Path, episodes: int, seed: int) -> None:
    """``raea collect`` of ``episodes`` a task into ``out`` (resumed where it stopped), unless done."""
    from raea.sim.collect import CollectCmd, run_collect

    if _done(g, out).exists():
        return
    _log(
        f"collect {tasks if len(tasks) < 60 else str(tasks.count(',') + 1) + ' tasks'} x {episodes} -> {out}"
    )
    cmd = CollectCmd(g.spec.name, tasks, out, episodes=episodes, seed=seed, workers=g.workers, progress=False)
    if run_collect(cmd) != 0:
        raise UserError(f"collection into {out} gave up on some episodes; see its summary above")
    _mark(g, out)


def banks(g: Generalist) -> None:
    """The training tasks' bank, then one copy per N with the held-out tasks' N demos added (atomic); of
    the cameras and of the state view, as the methods need them."""
    from raea.bank import MemoryBank, add_episodes
    from raea.bank.commands import BuildCmd, run_build
    from raea.datasets import open_dataset
    from raea.encoders import encoders_for

    for state in g.views:
        train = g.bank(state=state)
        if not _done(g, train).exists():
            _log(f"bank build {g.work / 'demos' / 'train'} -> {train}")
            p = g.preset
            build = BuildCmd(
                source=(g.work / "demos" / "train",),
                out=train,
                fragment_length=p.fragment_length,
                stride=p.stride,
                cameras=STATE["cameras"] if state else None,
                progress=False,
            )
            run_build(build)
            _mark(g, train)
        for n in g.preset.demos:
            grown = g.bank(n, state)
            if _done(g, grown).exists():
                continue
            _log(f"bank add the held-out tasks' {n} demos -> {grown}")
            tmp = grown.with_name(grown.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(train, tmp)
            encoder = encoders_for(MemoryBank.open(tmp).manifest["encoder"])
            sources = [(str(g.demos_dir(t, n)), open_dataset(g.demos_dir(t, n))) for t in g.heldout]
            add_episodes(tmp, sources, encoder, progress=False)
            shutil.rmtree(grown, ignore_errors=True)
            tmp.rename(grown)
            _mark(g, grown)


def train_generalists(g: Generalist, seed: int, report: Path, threads: int | None = None) -> None:
    """The generalist networks of ``seed`` the methods need (resumable, like any ``raea train``), ``g.workers``
    at a time (one thread each unless ``threads`` says otherwise, as :func:`make_runs`); each one's training
    summary is kept with the report."""
    from raea.atomic import write_json_atomic
    from raea.eval.reproduce.generalist_report import network_record

    p = g.preset
    networks: tuple[tuple[str, str, dict[str, Any]], ...] = (
        ("gen", "the generalist", {}),
        ("gen-interp", "the generalist with REGENT's interpolation", {"anchor_training": p.interp}),
        ("gen-blind", "the generalist that must read its memory", BLIND),
        ("gen-rel", "the same, its fragments' observations relative", RELATIVE),
        ("gen-few", "the same, trained with a memory of 1-5 demos", FEW),
        ("gen-few-interp", "the same with REGENT's interpolation", {**FEW, "anchor_training": p.interp}),
        ("mtbc", "multi-task BC", {"k": 0}),
        ("mtbc-state", "multi-task BC on the simulator state", {**STATE, "k": 0}),
        (
            "mtbc-state-long",
            f"the same, {p.long_steps} steps",
            {**STATE, "k": 0, "steps": p.long_steps},
        ),
        (
            "mtbc-state-wide",
            f"the same on {p.wide_episodes} demos a training task",
            {**STATE, "k": 0, "demos": WIDE},
        ),
        ("gen-rel-state", "gen-rel on the simulator state", {**RELATIVE, **STATE}),
        ("gen-state", "the generalist on REGENT's inputs (its state, no instruction)", SEES_STATE),
        (
            "gen-state-interp",
            "the same with REGENT's interpolation",
            {**SEES_STATE, "anchor_training": p.state_interp},
        ),
    )
    needed = [n for n in networks if any(KIND.get(m) == n[0] for m in p.methods)]
    pending = [n for n in needed if not (g.generalist(n[0], seed) / DONE).exists()]
    for kind, name, _ in pending:
        _log(f"train {name}, seed {seed} -> {g.generalist(kind, seed)}")
    if g.workers <= 1 or len(pending) <= 1:
        for kind, _, extra in pending:
            _train_network(g, kind, seed, extra, threads)
    else:
        from raea.eval.reproduce.stages import in_pool

        in_pool(
            _train_network, [(g, kind, seed, extra, threads or 1) for kind, _, extra in pending], g.workers
        )
    for kind, _, _ in needed:
        summary = json.loads((g.generalist(kind, seed) / "train_summary.json").read_text())
        write_json_atomic(network_record(report, kind, seed), summary)


def _train_network(g: Generalist, kind: str, seed: int, extra: dict[str, Any], threads: int | None) -> None:
    from raea.train.commands import TrainCmd, run_training

    p, out = g.preset, g.generalist(kind, seed)
    options = {**p.gen, **extra, **({"threads": threads} if threads else {})}
    cmd = TrainCmd(
        demos=g.work / "demos" / options.pop("demos", "train"),
        out=out,
        bank=None if kind in MULTITASK_BC else g.bank(state=on_state(kind)),
        seed=seed,
        steps=options.pop("steps", p.gen_steps),
        val_demos=g.work / "demos" / "val",
        method=kind,
        progress=False,
        **options,
    )
    run_training(cmd)
    (out / DONE).write_text(_now())


def make_run(g: Generalist, job: Job, threads: int | None = None) -> None:
    """Trains, fine-tunes or assembles one job's run folder, unless it is done."""
    if (job.run / DONE).exists():
        return
    from raea.train.commands import TrainCmd, run_training

    p, m = g.preset, job.method
    demos = g.demos_dir(job.task, max(job.demos, min(p.demos)))
    common: dict[str, Any] = {
        "seed": job.seed,
        "progress": False,
        "method": m,
        **({"threads": threads} if threads else {}),
    }
    _log(f"{m} {job.task} N={job.demos} seed {job.seed}")
    state = on_state(m)
    if m in ANCHORED:
        _anchored_copy(g, job, threads)
    elif m in ("play", "play-state"):
        from raea.baselines.play import build_play

        build_play(g.bank(job.demos, state), demos, job.run, scope="task", seed=job.seed)
    elif m in KIND and m not in FINE_TUNED:  # a generalist with the N demos in memory, zero steps
        scope = "instruction" if m == "gen-instr" else "task"
        anchor = {"gen-anchor": p.anchor, "gen-state-anchor": p.state_interp}.get(m)
        init = g.generalist(KIND[m], job.seed)
        cmd = TrainCmd(
            demos=demos,
            out=job.run,
            bank=g.bank(job.demos, state),
            init=init,
            steps=0,
            retrieval_scope=scope,
            anchor=anchor,
            **common,
        )
        run_training(cmd)
    elif m in FINE_TUNED:
        kind = KIND[m]
        # the instruction is dropped as often as in the network's own training (gen-state: always)
        dropout = SEES_STATE["instruction_dropout"] if state else p.gen.get("instruction_dropout", 0.0)
        retrieves = kind not in MULTITASK_BC
        options = {"instruction_dropout": dropout} if retrieves else {}
        cmd = TrainCmd(
            demos=demos,
            out=job.run,
            bank=g.bank(job.demos, state) if retrieves else None,
            init=g.generalist(kind, job.seed),
            retrieval_scope="task" if retrieves else "all",
            batch_size=int(p.gen.get("batch_size", 32)),
            **fine_tune_options(p, m, g.work / "demos" / "train"),
            **options,
            **common,
        )
        run_training(cmd)
    elif m in ("bc", "raea", "bc-state"):
        bank = g.bank() if m == "raea" else None
        views = STATE if state else {}
        cmd = TrainCmd(
            demos=demos, out=job.run, bank=bank, k=4 if bank else 0, steps=p.task_steps, **views, **common
        )
        run_training(cmd)
    else:
        raise UserError(f"unknown generalist method {m!r}.{suggest(m, METHODS)}")
    _label(job)
    (job.run / DONE).write_text(_now())


def _anchored_copy(g: Generalist, job: Job, threads: int | None) -> None:
    """An :data:`ANCHORED` method's run: its base method's run of the same job (made first if it is not
    done), anchored at inference with its view's interpolation lambda (the rule that chose it is the
    same for images and states) by :func:`anchored_run`; a retrieval-off base gets the task's memory."""
    base = g.job(ANCHORED[job.method], job.task, job.demos, job.seed)
    make_run(g, base, threads)
    state = on_state(job.method)
    lam = g.preset.state_interp if state else g.preset.interp
    anchored_run(base.run, job.run, lam, g.bank(job.demos, state), job.task)


def anchored_run(base: Path, out: Path, anchor: float, memory: Path, task: str) -> None:
    """``out``: the run ``base`` with its weights copied (not trained again) and REGENT's output anchoring
    at inference, lambda ``anchor``; so the two differ by the anchoring alone. A retrieval-off ``base``
    (``k = 0``) is anchored to the bank ``memory``, restricted to ``task`` (its network still retrieves
    nothing; a retrieving one keeps its own bank). ``out`` is replaced; its ``config.json``, written last,
    is its commit point."""
    from raea.run import read_run_config, write_run_config

    if out.exists():  # a copy cut off before its marker
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for name in (
        p.name for p in base.iterdir() if p.is_file() and p.name.endswith((".safetensors", ".json"))
    ):
        if name != "config.json":
            shutil.copy2(base / name, out / name)
    cfg = read_run_config(base)
    updates: dict[str, Any] = {"anchor": anchor}
    if not cfg.get("retrieval"):
        from raea.bank import MemoryBank
        from raea.policy.persistence import bank_identity

        updates |= {
            "bank_path": memory.resolve(),
            "bank_identity": bank_identity(MemoryBank.open(memory)),
            "memory_tasks": [task],
            "retrieval_scope": "task",
        }
    write_run_config(out, cfg.with_updates(**updates))


def make_runs(g: Generalist, jobs: Sequence[Job], threads: int | None = None) -> None:
    """:func:`make_run` for every job not done, ``g.workers`` at a time (spawned processes, one thread
    each unless ``threads`` says otherwise: two small training runs fill two cores better than one run on
    two threads). A failed run stops the comparison after the others end. The :data:`ANCHORED` methods'
    copies come after every other run, so that no copy races the run it copies."""
    pending = [j for j in jobs if not (j.run / DONE).exists()]
    for phase in (
        [j for j in pending if j.method not in ANCHORED],
        [j for j in pending if j.method in ANCHORED],
    ):
        if g.workers <= 1 or len(phase) <= 1:
            for job in phase:
                make_run(g, job, threads)
            continue
        from raea.eval.reproduce.stages import in_pool

        in_pool(make_run, [(g, job, threads or 1) for job in phase], g.workers)


def _label(job: Job) -> None:
    """The evaluation cell's key in the run's config: method, demos, seed."""
    from raea.run import read_run_config, write_run_config

    cfg = read_run_config(job.run)
    write_run_config(job.run, cfg.with_updates(method=job.method, num_demos=job.demos, seed=job.seed))


def evaluate(g: Generalist, jobs: Sequence[Job]) -> list:
    """Rolls every job's run out on its task from the same starts (finished cells are reused)."""
    from raea.eval.rollout import evaluate_runs

    p = g.preset
    result = evaluate_runs(
        [(j.run, [j.task]) for j in jobs],
        out=g.work / "eval",
        rollouts=p.rollouts,
        seeds=(0,),
        suite=g.suite,
        videos=p.videos,
        workers=g.workers,
        max_steps=p.max_steps,
        progress=False,
        return_steps=p.return_steps,
    )
    return list(result.cells)


def references(g: Generalist) -> list:
    """The scripted expert's and a uniform random policy's cells on the same starts (for REGENT's
    normalised return: (R - R_random) / (R_expert - R_random), per task)."""
    from raea.run import RunConfig, write_run_config

    jobs = []
    for kind in ("expert", "random"):
        run = g.work / "runs" / kind
        if not (run / "config.json").is_file():
            write_run_config(
                run,
                RunConfig(
                    kind,
                    method=kind,
                    suite=g.suite,
                    seed=0,
                    extra={"action_dim": g.spec.embodiment.action_dim},
                ),
            )
        jobs += [Job(kind, t, 0, 0, run) for t in g.heldout]
    return evaluate(g, jobs)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _done(g: Generalist, folder: Path) -> Path:
    """The marker of a finished dataset or bank (kept outside it, so the folder holds only its own files)."""
    return g.work / "done" / str(folder.relative_to(g.work)).replace("/", "__")


def _mark(g: Generalist, folder: Path) -> None:
    marker = _done(g, folder)
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(_now())


def run(g: Generalist, report: Path, threads: int | None = None) -> Path:
    """Every stage, seed-major and N by N; the report is rewritten after each (seed, N). Returns its path."""
    from raea.eval.reproduce.generalist_report import write_report
    from raea.eval.reproduce.record import record_cells

    g.work.mkdir(parents=True, exist_ok=True)
    (g.work / "preset.json").write_text(json.dumps(asdict(g.preset), indent=2))
    collect(g)
    banks(g)
    refs = references(g)
    record_cells(report, refs)
    cells: list = []
    path = report / "REPORT.md"
    for seed in g.preset.train_seeds:
        train_generalists(g, seed, report, threads)
        jobs = g.jobs(seed)
        for i, n in enumerate(g.preset.demos):  # zero-shot MT-BC (N = 0) goes with the first N
            group = [j for j in jobs if j.demos == n or (i == 0 and j.demos == 0)]
            make_runs(g, group, threads)
            found = evaluate(g, group)
            record_cells(report, found)
            cells += found
            path = write_report(g, cells, refs, report)
            _log(f"seed {seed}, N = {n} done; report {path}")
    return path


def _covered(g: Generalist, cell: Any) -> bool:
    """Whether the preset's methods, held-out tasks, seeds and N cover ``cell`` (zero-shot cells at N = 0
    included), or it is a reference (the expert's, the random policy's) of a held-out task."""
    k, p = cell.key, g.preset
    if k.task not in g.heldout:
        return False
    if k.method in ("expert", "random"):
        return True
    return k.method in p.methods and k.train_seed in p.train_seeds and (k.demos in p.demos or k.demos == 0)


def gather_cells(g: Generalist, report: Path, sources: Sequence[Path]) -> int:
    """Copies into the record of ``report`` the cells of other comparisons' records (``sources``, report
    folders) that the preset covers, and their networks' training summaries; returns how many cells were
    new. Nothing is written unless every covered cell, recorded or gathered, was evaluated under one
    protocol (rollouts, evaluation seeds, step limit, return steps), so that all come from the same
    starts, and no gathered cell contradicts the recorded cell of its key (start by start)."""
    from raea.atomic import write_json_atomic
    from raea.eval.cells import load_cells
    from raea.eval.reproduce.generalist_report import network_record
    from raea.eval.reproduce.record import record_cells

    def protocol(c: Any) -> tuple:
        return (c.params.rollouts, c.params.seeds, c.params.max_steps, c.params.return_steps)

    have = {c.key: c for c in load_cells(report) if _covered(g, c)}
    new: dict = {}
    for source in sources:
        if not (source / "cells").is_dir():
            raise UserError(f"--cells-from {str(source)!r}: no record of cells there (no cells/ folder)")
        for c in (c for c in load_cells(source) if _covered(g, c)):
            before = have.get(c.key) or new.get(c.key)
            if before is not None and before.by_start() != c.by_start():
                raise UserError(
                    f"--cells-from {str(source)!r}: its cell {c.key} differs from the one already recorded "
                    "(the same cell measured twice); remove one of them"
                )
            if before is None:
                new[c.key] = c
    seen: dict[tuple, Any] = {}
    for c in [*have.values(), *new.values()]:
        seen.setdefault(protocol(c), c)
    if len(seen) > 1:
        (a, ca), (b, cb) = list(seen.items())[:2]
        raise UserError(
            f"the cells were evaluated under different protocols (rollouts, seeds, step limit, return steps): "
            f"{a} ({ca.key}) and {b} ({cb.key}); they do not share their starts"
        )
    summaries: dict[Path, Any] = {}  # the networks' training summaries, read (and checked) before writing
    for kind in {KIND[m] for m in g.preset.methods if m in KIND}:
        for seed, source in ((s, src) for s in g.preset.train_seeds for src in sources):
            summary, mine = network_record(source, kind, seed), network_record(report, kind, seed)
            if summary.is_file() and not mine.is_file() and mine not in summaries:
                try:
                    summaries[mine] = json.loads(summary.read_text())
                except (ValueError, UnicodeDecodeError) as e:
                    raise UserError(
                        f"--cells-from: {summary} is not a readable training summary ({e})"
                    ) from e
    record_cells(report, list(new.values()))
    for mine, record in summaries.items():
        mine.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(mine, record)
    return len(new)


def rewrite_report(g: Generalist, report: Path, sources: Sequence[Path] = ()) -> Path:
    """The report written again from the cells recorded under ``report/cells`` that the preset's seeds,
    N and methods cover (zero-shot cells at N = 0 included), after gathering those of ``sources`` into
    that record (:func:`gather_cells`); nothing is run."""
    from raea.eval.cells import load_cells
    from raea.eval.reproduce.generalist_report import write_report

    if sources:
        _log(f"{gather_cells(g, report, sources)} cells gathered into {report / 'cells'}")
    recorded = load_cells(report)
    refs = [c for c in recorded if c.key.method in ("expert", "random") and c.key.task in g.heldout]
    p = g.preset
    cells = [c for c in recorded if c.key.method not in ("expert", "random") and _covered(g, c)]
    if not cells:
        raise UserError(
            f"{report}: no recorded cells of the methods {', '.join(p.methods)} at N in {list(p.demos)} "
            f"and seeds {list(p.train_seeds)} (run the comparison first)"
        )
    return write_report(g, cells, refs, report, rewritten=True)
