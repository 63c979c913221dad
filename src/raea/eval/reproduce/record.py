"""The reproduction's record: its finished evaluation cells, kept with the report (``<report>/cells/``).

The work folder is large and not committed, so it can be lost (a new machine). After each batch of runs is
evaluated its cells are copied into the record; a run whose cell is in the record under the same protocol
(rollouts, evaluation seeds, step limit, cameras, image size) is not trained or evaluated again, and
``--report-only`` reads the record when the work folder has no cell. Delete a cell to redo its run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from raea.eval.cells import CellKey, CellResult, load_cells, save_cell
from raea.eval.reproduce.stages import Job, Reproduction


def cell_key(r: Reproduction, job: Job) -> CellKey:
    """The evaluation cell a job fills."""
    return CellKey(r.suite, job.task, job.demos, job.seed, job.method)


def finished_cells(r: Reproduction, work: Path, jobs: Sequence[Job]) -> list[CellResult]:
    """The stored evaluation cells of ``jobs`` that this reproduction's evaluation would reuse as they are.

    A cell counts when its key is a job's, it came from that job's run folder, and it was evaluated with
    the reproduction's rollouts, evaluation seeds and step limit; any other stored cell is ignored.
    """
    wanted = {cell_key(r, j): j.run.resolve() for j in jobs}
    return [
        c
        for c in load_cells(work / "eval")
        if wanted.get(c.key) == Path(c.policy).resolve()
        and (c.params.rollouts, c.params.seeds, c.params.max_steps) == (r.rollouts, (0,), r.max_steps)
    ]


def record_cells(report_dir: Path, cells: Sequence[CellResult]) -> None:
    """Copies finished cells into the record, ``<report_dir>/cells/`` (committed with the report)."""
    for cell in cells:
        save_cell(report_dir, cell)


def recorded_cells(r: Reproduction, report_dir: Path, jobs: Sequence[Job]) -> dict[Job, CellResult]:
    """The record's cells of ``jobs`` (job -> cell) evaluated with this reproduction's protocol: its
    rollouts, evaluation seeds, step limit, cameras and image size. The run folder that made a cell may
    be gone."""
    protocol = (r.rollouts, (0,), r.max_steps, r.cameras, r.size)
    stored = {
        c.key: c
        for c in load_cells(report_dir)
        if (c.params.rollouts, c.params.seeds, c.params.max_steps, c.params.cameras, c.params.image_size)
        == protocol
    }
    return {j: stored[cell_key(r, j)] for j in jobs if cell_key(r, j) in stored}


def group_cells(r: Reproduction, work: Path, report_dir: Path, jobs: Sequence[Job]) -> list[CellResult]:
    """The finished cells of ``jobs``: the work folder's, else the record's."""
    found = finished_cells(r, work, jobs)
    have = {c.key for c in found}
    return found + list(
        recorded_cells(r, report_dir, [j for j in jobs if cell_key(r, j) not in have]).values()
    )
