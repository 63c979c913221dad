"""The reproduction report: tables like the paper's, bar charts like its Figures 5-6, ablations, videos.

Everything in the report is computed from the evaluation cells on disk, so rerunning the same command
regenerates the same report.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from raea.device import describe_machine
from raea.eval.stats import (
    ALL_TASKS_LABEL,
    CellId,
    Comparison,
    Summary,
    compare,
    format_comparison,
    summarise,
)


def _fmt(s: Summary | None) -> str:
    if s is None:
        return "–"
    spread = f" ± {100 * s.over_seeds.std:.1f}" if s.over_seeds.n > 1 else ""
    return f"{100 * s.rate:.1f}{spread} [{100 * s.ci_low:.0f}–{100 * s.ci_high:.0f}]"


def _table(rows: Sequence[Summary], methods: Sequence[str], tasks: Sequence[str], demos: int) -> str:
    index = {(r.method, r.task): r for r in rows if r.demos == demos}
    cols = [*tasks, ALL_TASKS_LABEL]
    head = "| method | " + " | ".join("**mean**" if t == ALL_TASKS_LABEL else t for t in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for m in methods:
        if not any((m, t) in index for t in cols):
            continue
        lines.append(f"| {m} | " + " | ".join(_fmt(index.get((m, t))) for t in cols) + " |")
    return "\n".join(lines)


def _bar_chart(
    rows: Sequence[Summary],
    methods: Sequence[str],
    tasks: Sequence[str],
    demos: int,
    path: Path,
    title: str,
    label: Callable[[str], str] = str,
) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    index = {(r.method, r.task): r for r in rows if r.demos == demos}
    methods = [m for m in methods if any((m, t) in index for t in tasks)]
    if not methods:
        return False
    cols = [*tasks, ALL_TASKS_LABEL] if len(tasks) > 1 else list(tasks)
    x = np.arange(len(cols))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(cols) + 1), 3.2), dpi=120)
    for i, m in enumerate(methods):
        vals, lo, hi = [], [], []
        for t in cols:
            r = index.get((m, t))
            vals.append(100 * r.rate if r else 0.0)
            lo.append(100 * (r.rate - r.ci_low) if r else 0.0)
            hi.append(100 * (r.ci_high - r.rate) if r else 0.0)
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, vals, width, yerr=[lo, hi], capsize=2, label=m)
    ax.set_xticks(x, [label(c) if c != ALL_TASKS_LABEL else "mean" for c in cols], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{title} (95% Wilson intervals)", fontsize=9)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)  # clear of the bars
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _videos(cells: Sequence[Any], work: Path, out: Path, per_method: int = 1) -> list[tuple[str, str, bool]]:
    """Copies up to ``per_method`` rollout videos of each method into the report; returns (method, file, success)."""
    kept: list[tuple[str, str, bool]] = []
    counts: dict[str, int] = {}
    (out / "videos").mkdir(parents=True, exist_ok=True)
    for c in cells:
        for r in c.rollouts:
            if not r.video or counts.get(c.key.method, 0) >= per_method:
                continue
            src = work / "eval" / r.video
            name = f"{c.key.method}__{c.key.task}__demos{c.key.demos}__seed{c.key.train_seed}.mp4"
            if src.exists():
                shutil.copyfile(src, out / "videos" / name)
            elif not (out / "videos" / name).exists():  # a recorded cell whose work folder is gone
                continue
            counts[c.key.method] = counts.get(c.key.method, 0) + 1
            kept.append((c.key.method, f"videos/{name}", r.success))
    return kept


_ABLATION_TITLES = {
    "status": "status information (paper Table 3)",
    "modality": "query and instruction modalities (paper Table 2, the modalities the simulator gives)",
    "observation": "observation modalities, with and without retrieval (paper Table 2's observation rows)",
}
"""The report's section title of each ablation table."""


def _references(method: str) -> list[str]:
    """What an ablation variant is compared with: ``bc`` / ``mlp`` for the retrieval-off / MLP variants, else
    ``raea``; an observation variant with retrieval also with the same observation without it and with the
    MLP baseline seeing it (``raea-obs-X`` with ``bc-obs-X`` and ``mlp-obs-X``: does retrieval help once the
    policy sees more? paper Table 1)."""
    for base in ("bc", "mlp"):
        if method.startswith(base + "-"):
            return [base]
    if method.startswith("raea-obs-"):
        seen = method.removeprefix("raea-")
        return ["raea", "bc-" + seen, "mlp-" + seen]
    return ["raea"]


def _verdict(
    by_start: Mapping[CellId, Mapping[int, bool]], demos_list: Sequence[int], methods: Sequence[str]
) -> list[str]:
    """One line per (demos, baseline): RAEA against the baseline (:func:`raea.eval.stats.compare`), then
    each other method against its references among ``methods`` (:func:`_references`: with point-cloud
    variants run as main methods, paper Table 1's pairs: ``raea-obs-pointcloud`` against
    ``bc-obs-pointcloud`` and ``mlp-obs-pointcloud``, each of those against the image-only method).

    Only the (task, training seed) cells both have count, so a partial run stays honest. Each line gives the
    pooled rates with Wilson intervals, their difference with Newcombe's 95% interval (the paired form, as
    every method rolls out from the same evaluation starts; the verdict: a difference only where it
    excludes 0), the difference per training seed (the pooled interval leaves training noise out) and an
    exact McNemar test on the paired starts: only those where one succeeded and the other failed tell
    the two apart.
    """
    lines = []
    for n in demos_list:
        pairs = [("raea", m) for m in methods if m != "raea"]
        pairs += [
            (m, ref)
            for m in methods
            if m != "raea"
            for ref in _references(m)
            if ref != "raea" and ref in methods
        ]
        for ours, theirs in pairs:
            c = compare(by_start, ours, theirs, n)
            if c is not None:
                lines.append(f"- {n} demos, {format_comparison(c)}")
    return lines


def _robots(cells: Sequence[Any], methods: Sequence[str]) -> list[str]:
    """For a bank of several robots: the share of each method's retrieved fragments that are the evaluated
    robot's own (the rest are other robots'), over its rollouts; nothing when every bank holds one robot."""
    shares = {
        m: [v for c in cells if c.key.method == m and (v := c.retrieval_own_robot) is not None]
        for m in methods
    }
    if all(v == 1.0 for values in shares.values() for v in values):
        return []
    lines = [
        f"- `{m}`: {100 * sum(values) / len(values):.1f}% of the evaluated robot's own"
        for m, values in shares.items()
        if values
    ]
    return ["## Which robots' fragments were retrieved", "", *lines, ""]


def _multiplicity(comparisons: Sequence[Comparison]) -> list[str]:
    """A warning that many comparisons each at 95% find some difference by chance, and which ones pass a
    Bonferroni correction of the paired (McNemar) test."""
    k = len(comparisons)
    if k < 2:
        return []
    threshold = 0.05 / k
    passed = [f"{c.ours} vs {c.theirs}" for c in comparisons if c.p_paired < threshold]
    return [
        "## Many comparisons",
        "",
        f"The ablation sections make {k} comparisons. Even with no real effect, each 95% interval excludes 0 "
        f"with probability 0.05, so about {k / 20:.1f} of them would by chance. A Bonferroni correction "
        f"asks p < 0.05 / {k} = {threshold:.4f} of the exact McNemar test: "
        + (
            f"{', '.join(passed)} pass{'es' if len(passed) == 1 else ''} it." if passed else "none passes it."
        ),
        "",
    ]


def _progress(progress: Mapping[str, Sequence[str]] | None) -> list[str]:
    if not progress:
        return []
    done, left = list(progress.get("groups_done", ())), list(progress.get("groups_left", ()))
    if not left:
        return []
    partial = "; ".join(progress.get("partial", ()))
    return [
        "## Progress",
        "",
        f"This report is partial: {len(done)} of {len(done) + len(left)} groups are finished "
        f"(done: {'; '.join(done) or 'none'}). Still to run: {'; '.join(left)}. "
        + (f"In progress: {partial}, whose cells are in the tables below. " if partial else "")
        + "Rerunning the same command continues.",
        "",
    ]


def _ablation(
    name: str,
    methods: Sequence[str],
    n: int,
    cells: Sequence[Any],
    rows: Sequence[Summary],
    main_methods: Sequence[str],
    tasks: Sequence[str],
    spec: Any,
    out: Path,
    notes: Mapping[str, str],
) -> tuple[list[str], list[Comparison]]:
    """One ablation's report section (table, chart, legend, comparisons) and its comparisons."""
    present = {r.method for r in rows if r.demos == n} & set(methods)
    variants = present - set(main_methods)
    if not variants:  # an ablation table needs an ablation method, not just main ones
        return [], []
    # the main methods' rows over the training seeds the variants have, so a partial run's table compares
    # like with like (as the comparisons below do)
    seeds = {c.key.train_seed for c in cells if c.key.method in variants and c.key.demos == n}
    same_seeds = summarise(c.outcome() for c in cells if c.key.train_seed in seeds)
    seed_note = f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
    md = [f"## Ablation: {_ABLATION_TITLES.get(name, name)}, {n} demos", "", f"Training {seed_note}.", ""]
    md += [_table(same_seeds, methods, tasks, n), ""]
    fig = out / f"ablation_{name}_{n}demos.png"
    title = f"Ablation: {name}, {n} demos, {seed_note}"
    if _bar_chart(same_seeds, methods, tasks, n, fig, title, spec.short_name):
        md += [f"![Ablation: {name}]({fig.name})", ""]
    legend = [f"- `{m}`: {notes[m]}" for m in methods if m in present and m in notes]
    md += [*legend, ""] if legend else []
    by_start = {c.cell_id: c.by_start() for c in cells}
    found = (compare(by_start, m, ref, n) for m in methods if m in variants for ref in _references(m))
    done = [c for c in found if c is not None]
    if done:
        md += ["Each variant against its references, on the cells both have:", ""]
        md += [f"- {format_comparison(c)}" for c in done] + [""]
    return md, done


def write_report(
    cells: Sequence[Any],
    preset: Any,
    *,
    spec: Any,
    work: Path,
    out: Path,
    main_methods: Sequence[str],
    ablations: Mapping[str, Sequence[str]],
    notes: Mapping[str, str] | None = None,
    progress: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Writes ``out/report.md`` (+ ``summary.json``, bar charts, videos) from evaluation cells.

    ``spec`` is the suite's :class:`~raea.sim.base.SuiteSpec` (titles, figure names, task labels);
    ``notes`` maps a method to what it changes; each ablation table is followed by those of its methods.
    """
    out.mkdir(parents=True, exist_ok=True)
    outcomes = [c.outcome() for c in cells]
    by_start = {c.cell_id: c.by_start() for c in cells}
    rows = summarise(outcomes)
    tasks, demos_list = list(preset.tasks), sorted({c.key.demos for c in cells if c.key.demos is not None})
    md = [
        f"# RAEA on {spec.title}: reproduction report",
        "",
        f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on a {describe_machine()}. "
        f"Preset: `{json.dumps(asdict(preset))}`.",
        "",
        "Cells: success rate in % over pooled rollouts, `± std` over training seeds (when >1 seed), "
        "[95% Wilson interval]. Evaluation seeds are disjoint from demo seeds; the bank holds no evaluated task.",
        "",
        *_progress(progress),
    ]
    for n in demos_list:
        md += [f"## {n} demonstrations", "", _table(rows, main_methods, tasks, n), ""]
        fig = out / f"{spec.name}_{n}demos.png"
        if _bar_chart(
            rows, main_methods, tasks, n, fig, f"{spec.title}, {n} demonstrations", spec.short_name
        ):
            md += [f"![{spec.title}, {n} demos]({fig.name})", ""]
    md += [
        "## Does retrieval help here?",
        "",
        *(_verdict(by_start, demos_list, main_methods) or ["- not enough cells yet"]),
        "",
        *_robots(cells, main_methods),
    ]
    ablation_comparisons: list[Comparison] = []
    if demos_list:
        n = min(demos_list)  # the ablations run at the smallest demo count
        for name, methods in ablations.items():
            section, found = _ablation(
                name, methods, n, cells, rows, main_methods, tasks, spec, out, notes or {}
            )
            md += section
            ablation_comparisons += found
    md += _multiplicity(ablation_comparisons)
    vids = _videos(cells, work, out)
    if vids:
        md += ["## Rollout videos", ""]
        md += [f"- [{m}]({path}) ({'success' if ok else 'failure'})" for m, path, ok in vids]
        md += [""]
    report = out / "report.md"
    report.write_text("\n".join(md))
    (out / "summary.json").write_text(
        json.dumps([{**asdict(r), "over_seeds": asdict(r.over_seeds)} for r in rows], indent=1)
    )
    return report
