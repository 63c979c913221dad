"""Ablation comparisons pooled over training seeds whose cells live in different places (paper Tables 2-3).

The ablations at training seeds 0 and 1 were evaluated from cells that are gone (they were in an uncommitted
work folder); their paired counts survive in ``results/metaworld-paper/ablations-seeds-0-1.json``. The later
seeds are in a report folder's record of cells (``<report>/cells/``). A paired comparison is a 2x2 table of
starts (both succeed, only the variant, only the reference, neither), and tables from disjoint starts add up,
so the pooled Newcombe interval and McNemar test need only those counts. Each comparison of the record is
computed from its cells with :func:`raea.eval.compare`, exactly as the report does.

    .venv/bin/python benchmarks/pool_paired.py --record results/metaworld-paper-seed2 \
        --earlier results/metaworld-paper/ablations-seeds-0-1.json

Prints a markdown table: each variant minus its reference over all seeds, the 95% paired interval, the
per-seed differences, the starts where only one succeeded, and the exact McNemar p.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from raea.eval import load_cells
from raea.eval.report import _references
from raea.eval.stats import compare, mcnemar_exact, paired_difference_interval


@dataclass(frozen=True)
class Paired:
    """One comparison's paired counts over some starts, and each seed's difference of rates."""

    pairs: int
    variant: int  # variant successes
    reference: int
    only_variant: int
    only_reference: int
    per_seed: dict[int, float]

    def __post_init__(self) -> None:
        if self.variant - self.reference != self.only_variant - self.only_reference:
            raise ValueError(
                f"inconsistent counts: successes {self.variant} - {self.reference} != "
                f"alone {self.only_variant} - {self.only_reference}"
            )

    def __add__(self, other: Paired) -> Paired:
        overlap = set(self.per_seed) & set(other.per_seed)
        if overlap:
            raise ValueError(f"training seed(s) {sorted(overlap)} counted twice")
        return Paired(
            self.pairs + other.pairs,
            self.variant + other.variant,
            self.reference + other.reference,
            self.only_variant + other.only_variant,
            self.only_reference + other.only_reference,
            {**self.per_seed, **other.per_seed},
        )

    def row(self, variant: str, reference: str) -> str:
        both = self.variant - self.only_variant
        neither = self.pairs - both - self.only_variant - self.only_reference
        low, high = paired_difference_interval(both, self.only_variant, self.only_reference, neither)
        diff = (self.variant - self.reference) / self.pairs
        seeds = ", ".join(f"{100 * self.per_seed[s]:+.1f}" for s in sorted(self.per_seed))
        p = mcnemar_exact(self.only_variant, self.only_reference)
        return (
            f"| `{variant}` | `{reference}` | {self.variant}/{self.pairs} vs {self.reference}/{self.pairs} | "
            f"{100 * diff:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}] | {seeds} | "
            f"{self.only_variant} / {self.only_reference} | {p:.2g} |"
        )


def earlier_counts(path: Path) -> tuple[int, dict[tuple[str, str], Paired]]:
    """The transcribed counts: (demos, (variant, reference) -> Paired)."""
    doc = json.loads(path.read_text())
    n = int(doc["starts_per_seed"])
    succ = {int(s): v for s, v in doc["successes"].items()}
    out = {}
    for c in doc["comparisons"]:
        v, r = c["variant"], c["reference"]
        out[(v, r)] = Paired(
            n * len(succ),
            sum(s[v] for s in succ.values()),
            sum(s[r] for s in succ.values()),
            int(c["only_variant"]),
            int(c["only_reference"]),
            {seed: (s[v] - s[r]) / n for seed, s in succ.items()},
        )
    return int(doc["demos"]), out


def record_counts(record: Path, demos: int) -> dict[tuple[str, str], Paired]:
    """Every variant-reference comparison the record's cells allow, paired by start."""
    cells = load_cells(record)
    if not cells:
        raise SystemExit(f"no cells under {record / 'cells'}")
    by_start = {c.cell_id: c.by_start() for c in cells}
    methods = sorted({c.key.method for c in cells if c.key.demos == demos})
    out = {}
    for m in methods:
        for ref in ["bc"] if m == "raea" else _references(m):
            c = compare(by_start, m, ref, demos)
            if c is None or ref not in methods:
                continue
            if not c.paired_interval:
                raise SystemExit(f"{m} vs {ref}: the record's rollouts are not all paired by start")
            per_seed = {}
            for seed in sorted({s for _, s in c.cells}):
                one = compare({k: v for k, v in by_start.items() if k[3] == seed}, m, ref, demos)
                assert one is not None  # the pooled comparison has this seed's cells
                per_seed[seed] = one.diff
            out[(m, ref)] = Paired(
                c.pairs, c.ours_successes, c.theirs_successes, c.only_ours, c.only_theirs, per_seed
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--record", type=Path, required=True, help="report folder whose cells/ holds later seeds")
    ap.add_argument("--earlier", type=Path, required=True, help="transcribed counts of earlier seeds (JSON)")
    args = ap.parse_args()
    demos, earlier = earlier_counts(args.earlier)
    later = record_counts(args.record, demos)
    print(
        "| variant | reference | successes | difference (points) | per seed | alone: variant / reference | p |"
    )
    print("|---|---|---|---|---|---|---|")
    for key, counts in earlier.items():
        pooled = counts + later[key] if key in later else counts
        print(pooled.row(*key))
    missing = sorted(set(earlier) - set(later))
    if missing:
        print(f"\nnot in the record yet (earlier seeds only): {', '.join(f'{v} vs {r}' for v, r in missing)}")


if __name__ == "__main__":
    main()
