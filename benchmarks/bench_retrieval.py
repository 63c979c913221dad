"""Retrieval quality of the policy retriever on real collected data (paper §3.2).

From one LeRobot dataset of several tasks, the last ``--holdout`` episodes of every task are held out as
queries and the rest go into the bank; the bank never sees each episode's last instruction paraphrase,
which the text queries use (an unseen paraphrase). Queries are taken at ``--queries-per-episode`` evenly
spaced steps of each held-out episode: text-only (the unseen paraphrase), image-only (the step's frames,
mean over cameras) and text+image. Reports precision@k of "same task", and how many distinct episodes the
top-k covers with and without the diversity rule, for each bank stride in ``--strides`` (bank size vs
quality: this is the measurement behind the default stride).

    .venv/bin/python benchmarks/bench_retrieval.py --source /tmp/mw50 --work /tmp/bench_retrieval
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from raea.bank import BuildConfig, MemoryBank, Retriever, RetrieverConfig, build_bank
from raea.datasets import LeRobotDataset
from raea.encoders import load_encoders
from raea.schema import Episode


class BankPart:
    """The bank's share of a dataset: chosen episodes, each without its last instruction paraphrase."""

    def __init__(self, ds: LeRobotDataset, indices: list[int]) -> None:
        self.ds, self.indices, self.cameras = ds, indices, ds.cameras

    def __len__(self) -> int:
        return len(self.indices)

    def episode_meta(self, i: int) -> dict:
        return self.ds.episode_meta(self.indices[i])

    def load_episode(self, i: int, cameras: Any = None, images: bool = True) -> Episode:
        ep = self.ds.load_episode(self.indices[i], cameras=cameras, images=images)
        return replace(ep, instructions=ep.instructions[:-1] or ep.instructions)


def split(ds: LeRobotDataset, holdout: int) -> tuple[list[int], list[int]]:
    by_task: dict[str, list[int]] = defaultdict(list)
    for i in range(len(ds)):
        by_task[ds.episode_meta(i)["task"]].append(i)
    bank, queries = [], []
    for eps in by_task.values():
        if len(eps) <= holdout:
            raise SystemExit(f"task with episodes {eps} has too few episodes for --holdout {holdout}")
        bank += eps[:-holdout]
        queries += eps[-holdout:]
    return bank, queries


def query_features(ds: LeRobotDataset, indices: list[int], per_episode: int, enc: Any) -> dict[str, Any]:
    instr, obs, tasks = [], [], []
    for i in indices:
        ep = ds.load_episode(i, cameras=ds.cameras)
        steps = np.linspace(0, ep.length - 1, per_episode).astype(int)
        text = enc.encoders["text"].encode([ep.instructions[-1]])  # the paraphrase the bank never saw
        img = np.mean([enc.encoders["image"].encode(ep.images[c][steps]) for c in ds.cameras], axis=0)
        instr.append(np.repeat(text, len(steps), axis=0))
        obs.append(img)
        tasks += [ep.task] * len(steps)
    return {"instr_vec": np.concatenate(instr), "obs_vec": np.concatenate(obs), "task": np.asarray(tasks)}


def evaluate(
    bank: MemoryBank, enc: Any, q: dict[str, Any], ks: list[int], thresholds: list[float | None]
) -> list[dict]:
    rows = []
    modes = {"text": {"instr_vec": q["instr_vec"]}, "image": {"obs_vec": q["obs_vec"]}}
    modes["text+image"] = {**modes["text"], **modes["image"]}
    for k in ks:
        for threshold in thresholds:
            r = Retriever(bank, enc, RetrieverConfig(k=k, diversity_threshold=threshold))
            for mode, feats in modes.items():
                _, ids = r.retrieve(feats)
                p = bank.payload(ids)
                valid = p["valid"]
                same = (p["task"] == q["task"][:, None]) & valid
                distinct = [len(set(e[v])) for e, v in zip(p["episode_id"], valid, strict=True)]
                rows.append(
                    {
                        "k": k,
                        "diversity": threshold,
                        "query": mode,
                        "precision@k": round(float((same.sum(1) / np.maximum(valid.sum(1), 1)).mean()), 4),
                        "top1_same_task": round(float(same[:, 0].mean()), 4),
                        "distinct_episodes": round(float(np.mean(distinct)), 2),
                        "queries": len(q["task"]),
                    }
                )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="banks are built (and resumed) here")
    ap.add_argument("--holdout", type=int, default=1)
    ap.add_argument("--queries-per-episode", type=int, default=4)
    ap.add_argument("--strides", type=int, nargs="+", default=[8])
    ap.add_argument("--fragment-length", type=int, default=16)
    ap.add_argument("--k", type=int, nargs="+", default=[4, 8])
    ap.add_argument(
        "--thresholds", nargs="+", default=["0.9", "none"], help="diversity thresholds; none = off"
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    thresholds = [None if t.lower() == "none" else float(t) for t in args.thresholds]
    ds = LeRobotDataset(args.source)
    bank_idx, query_idx = split(ds, args.holdout)
    enc = load_encoders(("text", "image"))
    q = query_features(ds, query_idx, args.queries_per_episode, enc)
    results = []
    for stride in args.strides:
        root = args.work / f"bank_L{args.fragment_length}_S{stride}"
        cfg = BuildConfig(fragment_length=args.fragment_length, stride=stride)
        build_bank(root, [(str(args.source), BankPart(ds, bank_idx))], enc, cfg)
        bank = MemoryBank.open(root)
        for row in evaluate(bank, enc, q, args.k, thresholds):
            row.update(stride=stride, bank_fragments=len(bank), tasks=len(bank.tasks()))
            print(json.dumps(row), flush=True)
            results.append(row)
    meta = {
        "machine": "2-core CPU container",
        "source": str(args.source),
        "bank_episodes": len(bank_idx),
        "query_episodes": len(query_idx),
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    if args.out:
        args.out.write_text(json.dumps({"meta": meta, "rows": results}, indent=1))


if __name__ == "__main__":
    main()
