"""The generalist comparison's report: success against N with intervals, paired differences against
per-task BC, retrieval precision, REGENT's normalised return, a plot of success against N, and videos.

Everything is computed from the evaluation cells, so the same cells give the same report.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from raea.device import describe_machine
from raea.eval.reproduce.generalist_presets import MULTITASK_BC
from raea.eval.stats import compare, format_comparison, wilson_interval

ONE_SEED = ("play", "play-state")
"""Deterministic methods evaluated at the first training seed only: paired with every seed's cells."""


def _by_start(cells: Sequence[Any], demos: Sequence[int], seeds: Sequence[int]) -> dict:
    """(method, demos, task, seed) -> {env seed: success}, with the N-free and one-seed methods' cells
    standing in at every N and seed they cover."""
    out: dict = {}
    for c in cells:
        k = c.key
        ns = demos if k.method in MULTITASK_BC else [k.demos]
        ss = seeds if k.method in ONE_SEED else [k.train_seed]
        for n in ns:
            for s in ss:
                out[(k.method, n, k.task, s)] = c.by_start()
    return out


def _rate(cells: Sequence[Any]) -> str:
    k, n = sum(c.successes for c in cells), sum(c.n for c in cells)
    if not n:
        return "–"
    lo, hi = wilson_interval(k, n)
    per_seed: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for c in cells:
        per_seed[c.key.train_seed][0] += c.successes
        per_seed[c.key.train_seed][1] += c.n
    rates = [a / b for a, b in per_seed.values()]
    spread = ""
    if len(rates) > 1:
        mean = sum(rates) / len(rates)
        spread = f" ± {100 * (sum((r - mean) ** 2 for r in rates) / (len(rates) - 1)) ** 0.5:.1f}"
    return f"{100 * k / n:.1f}{spread} [{100 * lo:.0f}–{100 * hi:.0f}]"


def _cells_at(cells: Sequence[Any], method: str, n: int, task: str | None = None) -> list:
    want = 0 if method in MULTITASK_BC else n
    return [c for c in cells if c.key.method == method and c.key.demos == want and task in (None, c.key.task)]


def _returns(cells: Sequence[Any]) -> dict[str, float]:
    """Task -> mean episode return over the cells' rollouts (those that recorded one)."""
    sums: dict[str, list[float]] = defaultdict(list)
    for c in cells:
        sums[c.key.task] += [r.episode_return for r in c.rollouts if r.episode_return is not None]
    return {t: sum(v) / len(v) for t, v in sums.items() if v}


def normalised_return(cells: Sequence[Any], refs: Sequence[Any]) -> float | None:
    """REGENT's normalised return of ``cells``: per task (R - R_random) / (R_expert - R_random), averaged
    over the tasks, with the scripted expert's and the random policy's returns from the same starts."""
    mine = _returns(cells)
    expert = _returns([c for c in refs if c.key.method == "expert"])
    rand = _returns([c for c in refs if c.key.method == "random"])
    vals = [
        (mine[t] - rand[t]) / (expert[t] - rand[t])
        for t in mine
        if t in expert and t in rand and expert[t] - rand[t] > 1e-9
    ]
    return sum(vals) / len(vals) if vals else None


def _precision(cells: Sequence[Any]) -> str:
    vals = [c.retrieval_precision for c in cells if c.retrieval_precision is not None]
    return f"{100 * sum(vals) / len(vals):.1f}%" if vals else "–"


def _plot(g: Any, cells: Sequence[Any], refs: Sequence[Any], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    demos = list(g.preset.demos)
    methods = [m for m in g.preset.methods if any(_cells_at(cells, m, n) for n in demos)]
    if not methods:
        return False
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=120)
    for m in methods:
        xs, ys, lo, hi, rs = [], [], [], [], []
        for n in demos:
            at = _cells_at(cells, m, n)
            k, total = sum(c.successes for c in at), sum(c.n for c in at)
            if not total:
                continue
            low, high = wilson_interval(k, total)
            xs.append(n)
            ys.append(100 * k / total)
            lo.append(100 * (k / total - low))
            hi.append(100 * (high - k / total))
            rs.append(normalised_return(at, refs))
        style = "--" if m in MULTITASK_BC or m in ONE_SEED else "-"
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, linestyle=style, label=m)
        bx.plot(
            [x for x, r in zip(xs, rs, strict=True) if r is not None],
            [r for r in rs if r is not None],
            marker="o",
            linestyle=style,
            label=m,
        )
    for a, label in ((ax, "success rate (%), 95% Wilson"), (bx, "REGENT normalised return")):
        a.set_xscale("log")
        a.set_xticks(demos, [str(n) for n in demos])
        a.set_xlabel("demos of the new task (N)")
        a.set_ylabel(label)
    ax.set_ylim(0, 105)
    bx.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    fig.suptitle(f"{g.spec.title}: held-out tasks {', '.join(g.heldout)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def network_record(out: Path, kind: str, seed: int) -> Path:
    """Where the report keeps a generalist network's training summary (the work folder is not kept)."""
    return out / "networks" / f"{kind}__seed-{seed}.json"


def _training(g: Any, out: Path) -> list[str]:
    lines = []
    from raea.eval.reproduce.generalist_presets import KIND

    for kind in dict.fromkeys(KIND[m] for m in g.preset.methods if m in KIND):  # the methods' networks
        for seed in g.preset.train_seeds:
            path = network_record(out, kind, seed)
            if not path.is_file():
                path = g.generalist(kind, seed) / "train_summary.json"
            if path.is_file():
                s = json.loads(path.read_text())
                lines.append(
                    f"| {kind} | {seed} | {int(s.get('step', 0))} | {s.get('params', 0):,} | "
                    f"{s.get('val_mse_raw', float('nan')):.5f} | {s.get('total_seconds', 0) / 60:.0f} min |"
                )
    if not lines:
        return []
    head = [
        "| network | seed | steps | parameters | validation MSE (raw, training tasks) | wall |",
        "|---|---|---|---|---|---|",
    ]
    return ["## The generalists", "", *head, *lines, ""]


def _videos(cells: Sequence[Any], work: Path, out: Path) -> list[str]:
    import shutil

    (out / "videos").mkdir(parents=True, exist_ok=True)
    lines, seen = [], set()
    for c in sorted(cells, key=lambda c: -(c.key.demos or 0)):
        if c.key.method in seen:
            continue
        for r in c.rollouts:
            if r.video and (work / "eval" / r.video).exists():
                name = f"{c.key.method}__{c.key.task}__N{c.key.demos}.mp4"
                shutil.copyfile(work / "eval" / r.video, out / "videos" / name)
                lines.append(
                    f"- {c.key.method}, {c.key.task}, N = {c.key.demos}: [{name}](videos/{name}) ({'success' if r.success else 'failure'})"
                )
                seen.add(c.key.method)
                break
    return ["## Videos", "", *lines, ""] if lines else []


def write_report(
    g: Any, cells: Sequence[Any], refs: Sequence[Any], out: Path, rewritten: bool = False
) -> Path:
    """Writes ``out/REPORT.md`` (and the plot, and a few videos) from the cells; returns its path.

    ``rewritten``: the cells were recorded earlier (``--report-only``), perhaps on another machine: the
    header gives when they were measured rather than naming this machine."""
    from raea.eval.reproduce.generalist_presets import METHODS, VARIANT_OF, on_state

    out.mkdir(parents=True, exist_ok=True)
    p, demos = g.preset, list(g.preset.demos)
    methods = [m for m in p.methods if any(_cells_at(cells, m, n) for n in demos)]
    seeds = sorted({c.key.train_seed for c in cells}) or list(p.train_seeds)
    now = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if rewritten:
        finished = sorted(c.finished_at[:16].replace("T", " ") for c in cells if c.finished_at)
        span = f" from cells measured {finished[0]} to {finished[-1]} UTC" if finished else ""
        written = f"Rewritten {now}{span}."
    else:
        written = f"Written {now} on {describe_machine()}."
    counts = sorted({c.n for c in cells})
    rollouts = str(counts[0]) if len(counts) == 1 else f"{counts[0]}–{counts[-1]}" if counts else p.rollouts
    lines = [
        f"# A generalist that learns a new task from its memory: {g.spec.title}",
        "",
        written,
        f"Training tasks: {len(g.train_tasks)} ({p.train_tasks}), {p.train_episodes} demos each; held-out "
        f"tasks (never in the training data): {', '.join(g.heldout)}. {rollouts} rollouts per task and "
        f"training seed, the same starts for every method; training seeds finished: {seeds}.",
        "",
        "## Methods",
        "",
        *[f"- **{m}**: {METHODS[m]}" for m in p.methods],
        "",
        "## Success rate against N (pooled over tasks and seeds; ± the spread over seeds; [95% Wilson])",
        "",
        "| method | " + " | ".join(f"N = {n}" for n in demos) + " |",
        "|---|" + "---|" * len(demos),
    ]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(_rate(_cells_at(cells, m, n)) for n in demos) + " |")
    lines += [
        "",
        "Paired against per-task BC on the same N demos, from the same starts (a variant also against the "
        "method it changes, e.g. an anchored run against the same run unanchored):",
        "",
    ]
    by_start = _by_start(cells, demos, seeds)
    for n in demos:
        for m in methods:
            # every method against BC on images; a method of the state view against BC on states too
            bases = ("bc", "bc-state") if on_state(m) else ("bc",)
            variant = (VARIANT_OF[m],) if VARIANT_OF.get(m) not in (None, *bases) else ()
            for base in (*bases, *variant):
                c = compare(by_start, m, base, n) if m != base else None
                if c is not None:
                    lines.append(f"- N = {n}: {format_comparison(c)}")
    lines += [
        "",
        f"## REGENT's normalised return (first {p.return_steps} steps; 0 = random, 1 = the scripted expert)",
        "",
    ]
    lines += ["| method | " + " | ".join(f"N = {n}" for n in demos) + " |", "|---|" + "---|" * len(demos)]
    for m in methods:
        vals = [normalised_return(_cells_at(cells, m, n), refs) for n in demos]
        lines.append(f"| {m} | " + " | ".join("–" if v is None else f"{v:.2f}" for v in vals) + " |")
    lines += ["", "## Retrieval precision (share of retrieved fragments from the evaluated task)", ""]
    lines += ["| method | " + " | ".join(f"N = {n}" for n in demos) + " |", "|---|" + "---|" * len(demos)]
    for m in methods:
        if any(c.retrieval_precision is not None for n in demos for c in _cells_at(cells, m, n)):
            lines.append(f"| {m} | " + " | ".join(_precision(_cells_at(cells, m, n)) for n in demos) + " |")
    lines += ["", "## Per task", ""]
    for n in demos:
        lines += [
            f"N = {n}:",
            "",
            "| method | " + " | ".join(g.heldout) + " |",
            "|---|" + "---|" * len(g.heldout),
        ]
        for m in methods:
            lines.append(f"| {m} | " + " | ".join(_rate(_cells_at(cells, m, n, t)) for t in g.heldout) + " |")
        lines.append("")
    if _plot(g, cells, refs, out / "success_vs_n.png"):
        lines += ["![success against N](success_vs_n.png)", ""]
    lines += _training(g, out)
    lines += _videos(cells, g.work, out)
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path
