"""Does retrieval cross robots? The share of retrieved fragments that come from another robot.

A reproduction with ``raea-all-robots`` builds, for each evaluated task ``T``, a bank of the evaluated
robot's other tasks plus every task of the other robots (``banks/bank-robots-without-T``). This script
queries that bank with ``T``'s own bank fragments, taken from another task's bank where ``T`` is held
(the same robot, the same kind of demos as the policy's, none of them in the bank queried), under each
query rule, and counts how many of the top-k retrieved fragments are another robot's.

Query rules (``raea train --query``): ``both``, the paper's (instruction + observation at an episode's
first frame, then the observation: the keyframe of every fragment but the first is queried by
observation alone),
``text`` (the instruction) and ``image`` (the observation); and ``both-train``, the paper's rule as
training queries the bank (the retriever's query dropout, 0.7 of each feature's elements zeroed, with a
fixed generator). No network is trained; the vectors are the bank's own, so the result takes seconds.

    python benchmarks/cross_robot_retrieval.py --work out/reproduce-kitchen-pilot \
        --out benchmarks/results/cross_robot_retrieval_kitchen.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from raea.bank import MemoryBank, Retriever, RetrieverConfig
from raea.encoders import encoders_for
from raea.policy.batch import query_inputs

RULES = ("both", "text", "image", "both-train")


def held_fragments(banks: dict[str, Path], task: str) -> dict[str, np.ndarray]:
    """``task``'s fragments (instruction and observation vectors, first-frame flags) from the first other
    task's bank, which holds them."""
    other = next(t for t in banks if t != task)
    bank = MemoryBank.open(banks[other])
    rows = np.flatnonzero(bank.column("task") == task)
    pay = bank.payload(rows)
    return {
        "instr": pay["instr_vec"],
        "obs": pay["obs_vec"],
        "first": pay["start"] == 0,
        "robot": pay["embodiment"],
    }


def cross_share(bank_dir: Path, queries: dict[str, np.ndarray], rule: str, k: int) -> dict[str, float]:
    """The share of the top-``k`` fragments from another robot than the queries', and the share of
    queries whose first retrieved fragment is another robot's."""
    bank = MemoryBank.open(bank_dir)
    retriever = Retriever(bank, encoders_for(bank.manifest["encoder"]), RetrieverConfig(k=k))
    train = rule.endswith("-train")
    inputs = query_inputs(rule.removesuffix("-train"), queries["instr"], queries["obs"], queries["first"])
    _, ids = retriever.retrieve(inputs, training=train, rng=np.random.default_rng(0))
    robots = bank.payload(ids)["embodiment"]
    valid = ids >= 0
    other = (robots != queries["robot"][:, None]) & valid
    return {
        "other_robot_share": float(other.sum() / max(valid.sum(), 1)),
        "first_other_share": float(other[:, 0].mean()),
        "queries": int(len(ids)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="a reproduction's work folder with banks/")
    ap.add_argument("--k", type=int, default=4, help="fragments retrieved per query (1..64)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if not 1 <= args.k <= 64:
        raise SystemExit(f"--k must be in 1..64, got {args.k}")
    root = args.work / "banks"
    banks = {
        p.name.removeprefix("bank-robots-without-"): p for p in sorted(root.glob("bank-robots-without-*"))
    }
    if len(banks) < 2:
        raise SystemExit(
            f"{root}: needs the per-task banks of every robot (raea-all-robots), found {len(banks)}"
        )
    result: dict[str, dict] = {}
    for task, bank_dir in banks.items():
        queries = held_fragments(banks, task)
        result[task] = {rule: cross_share(bank_dir, queries, rule, args.k) for rule in RULES}
        own = MemoryBank.open(bank_dir)
        result[task]["bank"] = {
            e: int((own.column("embodiment") == e).sum()) for e in sorted(own.embodiments())
        }
    print(f"{'task':<20} {'bank (fragments per robot)':<44} " + " ".join(f"{r:>16}" for r in RULES))
    for task, r in result.items():
        bank = ", ".join(f"{e} {n}" for e, n in r["bank"].items())
        shares = " ".join(f"{100 * r[rule]['other_robot_share']:15.1f}%" for rule in RULES)
        print(f"{task:<20} {bank:<44} {shares}")
    print(f"(share of the top-{args.k} retrieved fragments that are another robot's)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"k": args.k, "tasks": result}, indent=1))


if __name__ == "__main__":
    main()
