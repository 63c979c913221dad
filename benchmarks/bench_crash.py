"""Crash-kill benchmark: SIGKILL every long raea job many times and check it always recovers.

The harness of ``tests/test_crash_kills.py`` (:mod:`crash_synth` in ``tests/``) at a larger scale: each
job runs as a real ``raea`` CLI process (``python -m raea.cli``, real encoders by default) and is killed
``--kills`` times at seeded moments found by polling its progress on disk (startup, an episode or
segment staged but not committed, just after a commit, between commits, while a checkpoint is written,
while the build or the run finishes), in chains of four kills that each end with a rerun to completion.
After every kill the committed state must be the previous one or a newer one and a consumer must get a
verified object or a ``UserError``; every chain must end bit-identical to an uninterrupted run, and
``raea data verify`` / ``raea bank verify`` / loading the run must pass.

    .venv/bin/python benchmarks/bench_crash.py                       # 20 kills per job, all four jobs
    .venv/bin/python benchmarks/bench_crash.py --kills 4 --jobs bank-build,bank-add --fake-encoders

Prints a markdown table: job, kills survived / attempted, reruns bit-identical, wall time (with the
reference run), and where the kills landed; ``--json`` also writes every kill's record.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import crash_synth as cs  # noqa: E402

JOBS = ("collect", "bank-build", "bank-add", "train")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills per job (default 20)")
    ap.add_argument("--jobs", default=",".join(JOBS), help=f"comma-separated, of {','.join(JOBS)}")
    ap.add_argument("--seed", type=int, default=0, help="seeds the kill delays")
    ap.add_argument("--fake-encoders", action="store_true", help="stand-in encoders for bank and train")
    ap.add_argument("--episodes", type=int, default=5, help="episodes the collect job collects")
    ap.add_argument("--steps", type=int, default=60, help="training steps of the train job")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None, help="write every kill's record here")
    ap.add_argument("--quiet", action="store_true", help="no per-kill log")
    args = ap.parse_args()
    jobs = [j.strip() for j in args.jobs.split(",") if j.strip()]
    unknown = sorted(set(jobs) - set(JOBS))
    if unknown:
        ap.error(f"unknown job(s) {unknown}; choose from {JOBS}")

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["HF_HUB_OFFLINE"] = "1"
    base = args.work or Path(tempfile.mkdtemp(prefix="bench-crash-"))
    base.mkdir(parents=True, exist_ok=True)
    cache = base / "raea-cache"
    cs.seed_cache(cache)
    os.environ["RAEA_CACHE"] = str(cache)
    fake = args.fake_encoders
    log = None if args.quiet else (lambda s: print(s, flush=True))
    t0 = time.perf_counter()

    inputs = base / "in"
    source, add, demos = inputs / "bank-source", inputs / "add-source", inputs / "demos"
    if not source.exists():
        cs.write_dataset(source, ["hammer-v3", "reach-v3", "push-v3"], 4, 60)
        cs.write_dataset(add, ["button-press-v3", "door-open-v3"], 3, 60)
        cs.write_dataset(demos, ["drawer-open-v3"], 4, 40)
    build = cs.BankBuildJob(base / "bank-build", fake, cache, source, commit_every=16)
    bank = build.base / "reference"
    results = []
    for name in jobs:
        job: cs.Job
        if name == "collect":
            job = cs.CollectJob(base / "collect", fake, cache, episodes=args.episodes)
        elif name == "bank-build":
            job = build
        else:
            if build.ref is None:
                build.reference()
            if name == "bank-add":
                job = cs.BankAddJob(base / "bank-add", fake, cache, bank, add)
            else:
                job = cs.TrainJob(base / "train", fake, cache, demos, bank, steps=args.steps, every=10)
        if job.ref is None:
            job.reference()
        if log:
            log(f"{name}: reference run {job.reference_s:.1f} s")
        result = cs.run_job(job, args.kills, seed=args.seed, log=log)
        if log:
            log(result.report())
        results.append(result)

    encoders = "stand-in encoders" if fake else "real encoders"
    print(f"\n{len(jobs)} job(s), {args.kills} kills each, {encoders}, seed {args.seed}, "
          f"{time.perf_counter() - t0:.0f} s in all, work folder {base}\n")  # fmt: skip
    print(cs.markdown_table(results))
    notes = sorted({n for r in results for n in r.notes})
    for n in notes:
        print(f"\nnote: {n}")
    for r in results:
        for p in r.problems + [f"kill {i}: {p}" for i, k in enumerate(r.records) for p in k.problems]:
            print(f"PROBLEM {r.job}: {p}")
    if args.json:
        args.json.write_text(
            json.dumps(
                [
                    {
                        "job": r.job,
                        "attempted": r.attempted,
                        "survived": r.survived,
                        "identical": r.identical,
                        "verified": r.verified,
                        "wall_s": r.wall_s,
                        "reference_s": r.reference_s,
                        "problems": r.problems,
                        "notes": sorted(r.notes),
                        "kills": [asdict(k) for k in r.records],
                    }
                    for r in results
                ],
                indent=1,
            )
        )
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
