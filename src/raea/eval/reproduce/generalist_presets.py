"""The generalist comparison's methods and presets (``raea reproduce metaworld-generalist``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from raea.errors import UserError, suggest

METHODS: dict[str, str] = {
    "gen": "the generalist, the N demos in its memory, zero gradient steps (retrieval: the task filter)",
    "gen-instr": "the same, retrieval restricted to the task inferred from the instruction",
    "gen-anchor": "gen with REGENT's output anchoring",
    "gen-ft": "the generalist fine-tuned on the N demos",
    "gen-ft-anchor": "gen-ft with REGENT's output anchoring at inference (the same weights)",
    "gen-interp": (
        "the generalist trained with REGENT's interpolation (its output mixed with the nearest retrieved "
        "fragment's actions, the loss on the mix), the N demos in its memory, zero gradient steps"
    ),
    "gen-blind": (
        "a generalist that must read its memory: no image or instruction of its own, only its proprio and "
        "the retrieved fragments' actions and proprio (no fragment names its task); the N demos in its "
        "memory, zero gradient steps"
    ),
    "gen-rel": "gen-blind, each fragment also showing its observation minus the current one",
    "gen-few": (
        "gen-rel trained as it is tested: each training episode retrieves from only 1-5 other demos of "
        "its task, not all of them"
    ),
    "gen-few-interp": "gen-few with REGENT's interpolation trained in (as gen-interp)",
    "mtbc": "multi-task BC (the generalist's network, retrieval off), zero-shot: it never saw the demos",
    "mtbc-ft": "multi-task BC fine-tuned on the N demos",
    "bc": "per-task BC trained on the N demos (the retrieval-off network of raea reproduce)",
    "raea": "per-task RAEA on the N demos, retrieving from the training tasks' bank (the paper's rule)",
    "play": "retrieve-and-play: the nearest fragment of the task's N demos, its actions played",
    "gen-rel-state": "gen-rel on the simulator state in place of images (REGENT's input), its own bank",
    "gen-state": (
        "REGENT's inputs: its own state and the retrieved fragments' actions, proprio and states relative "
        "to its own; no instruction"
    ),
    "gen-state-anchor": "gen-state with REGENT's output anchoring at inference",
    "gen-state-interp": "gen-state trained with REGENT's interpolation (REGENT's own recipe)",
    "gen-state-ft": "gen-state fine-tuned on the N demos (as gen-ft)",
    "gen-state-ft-anchor": "gen-state-ft with REGENT's output anchoring at inference (the same weights)",
    "gen-state-ft-long": "gen-state fine-tuned on the N demos for as many steps as per-task BC trains",
    "gen-state-ft-long-anchor": "gen-state-ft-long anchored at inference (as gen-state-ft-anchor)",
    "mtbc-state": "multi-task BC on the simulator state (mtbc's network, the state view), zero-shot",
    "mtbc-state-ft": "mtbc-state fine-tuned on the N demos (as mtbc-ft)",
    "mtbc-state-ft-anchor": (
        "mtbc-state-ft anchored at inference to the task's memory (the same weights; its network retrieves "
        "nothing, the memory serves the anchoring alone)"
    ),
    "mtbc-state-ft-long": "mtbc-state fine-tuned on the N demos for as many steps as per-task BC trains",
    "mtbc-state-ft-long-anchor": "mtbc-state-ft-long anchored at inference to the task's memory",
    "mtbc-state-ft-rehearse": (
        "mtbc-state fine-tuned on the N demos with its training tasks rehearsed: half of every batch from "
        "its own training demos, twice the steps (the N demos seen as often as in mtbc-state-ft)"
    ),
    "mtbc-state-ft-rehearse-anchor": "mtbc-state-ft-rehearse anchored at inference to the task's memory",
    "mtbc-state-long": (
        "mtbc-state trained the preset's long_steps (the paper budget, 20,000) even where --gen-steps "
        "shortens the other networks, zero-shot"
    ),
    "mtbc-state-long-ft": "mtbc-state-long fine-tuned on the N demos (as mtbc-state-ft)",
    "mtbc-state-long-ft-anchor": "mtbc-state-long-ft anchored at inference to the task's memory",
    "mtbc-state-wide": (
        "mtbc-state trained on the preset's wide_episodes demos per training task (the issue's 50) in place "
        "of train_episodes (20), the same steps, zero-shot"
    ),
    "mtbc-state-wide-ft": "mtbc-state-wide fine-tuned on the N demos (as mtbc-state-ft)",
    "mtbc-state-wide-ft-anchor": "mtbc-state-wide-ft anchored at inference to the task's memory",
    "bc-state": "per-task BC on the N demos' states",
    "bc-state-anchor": "bc-state anchored at inference to the task's memory of the N demos (the same weights)",
    "play-state": "retrieve-and-play by the state's distance (REGENT's 1-nearest-neighbour baseline)",
}
"""Method label -> what it is (the report's legend)."""


KIND: dict[str, str] = {
    "gen": "gen",
    "gen-instr": "gen",
    "gen-anchor": "gen",
    "gen-ft": "gen",
    "gen-ft-anchor": "gen",
    "gen-interp": "gen-interp",
    "gen-blind": "gen-blind",
    "gen-rel": "gen-rel",
    "gen-few": "gen-few",
    "gen-few-interp": "gen-few-interp",
    "mtbc": "mtbc",
    "mtbc-ft": "mtbc",
    "gen-rel-state": "gen-rel-state",
    "gen-state": "gen-state",
    "gen-state-anchor": "gen-state",
    "gen-state-interp": "gen-state-interp",
    "gen-state-ft": "gen-state",
    "gen-state-ft-anchor": "gen-state",
    "gen-state-ft-long": "gen-state",
    "gen-state-ft-long-anchor": "gen-state",
    "mtbc-state": "mtbc-state",
    "mtbc-state-ft": "mtbc-state",
    "mtbc-state-ft-long": "mtbc-state",
    "mtbc-state-ft-long-anchor": "mtbc-state",
    "mtbc-state-ft-rehearse": "mtbc-state",
    "mtbc-state-ft-rehearse-anchor": "mtbc-state",
    "mtbc-state-long": "mtbc-state-long",
    "mtbc-state-long-ft": "mtbc-state-long",
    "mtbc-state-wide": "mtbc-state-wide",
    "mtbc-state-wide-ft": "mtbc-state-wide",
}
"""Method -> the generalist network it runs (trained once per seed under ``WORK/KIND/seedS``)."""

ANCHORED: dict[str, str] = {
    "gen-ft-anchor": "gen-ft",
    "gen-state-ft-anchor": "gen-state-ft",
    "gen-state-ft-long-anchor": "gen-state-ft-long",
    "mtbc-state-ft-anchor": "mtbc-state-ft",
    "mtbc-state-ft-long-anchor": "mtbc-state-ft-long",
    "mtbc-state-ft-rehearse-anchor": "mtbc-state-ft-rehearse",
    "mtbc-state-long-ft-anchor": "mtbc-state-long-ft",
    "mtbc-state-wide-ft-anchor": "mtbc-state-wide-ft",
    "bc-state-anchor": "bc-state",
}
"""Method -> the method whose run it is, anchored at inference (lambda: its view's interpolation lambda,
``state_interp`` or ``interp``): it copies that run's weights rather than training them again, so the two
differ by the anchoring alone. A retrieval-off run (``bc-state``, ``mtbc-state-ft``) is given the bank of
the task's N demos to anchor to: its network still retrieves nothing, which separates what anchoring to
the memory gives from what a network that reads the memory gives."""

MULTITASK_BC = ("mtbc", "mtbc-state", "mtbc-state-long", "mtbc-state-wide")
"""The retrieval-off networks (multi-task BC), and their zero-shot methods: they never see the N demos, so
each is evaluated once per seed (N = 0)."""

ON_REQUEST = (
    "mtbc-state-long",
    "mtbc-state-long-ft",
    "mtbc-state-long-ft-anchor",
    "mtbc-state-wide",
    "mtbc-state-wide-ft",
    "mtbc-state-wide-ft-anchor",
)
"""Methods left out of the paper preset's default set (run them with ``--methods``): at the preset's own
``gen_steps`` (20,000) the ``-long`` ones repeat ``mtbc-state``, they differ only where ``--gen-steps``
shortens it; the ``-wide`` ones need ``wide_episodes`` demos of every training task collected (1,350
episodes more than the rest of the comparison, about half an hour on 2 cores)."""

LONG_FINE_TUNE = ("gen-state-ft-long", "mtbc-state-ft-long")
"""The fine-tuned methods that train ``task_steps`` steps (per-task BC's budget) rather than ``ft_steps``."""

REHEARSED = ("mtbc-state-ft-rehearse",)
"""The fine-tuned methods that rehearse their network's training demos (``raea train --rehearse``):
``rehearse_fraction`` of every batch, for ``ft_steps / (1 - rehearse_fraction)`` steps, so that the N demos
are seen as often as in the plain fine-tune."""

VARIANT_OF: dict[str, str] = {
    **ANCHORED,
    "gen-state-ft-long": "gen-state-ft",
    "mtbc-state-long-ft": "mtbc-state-ft",
    "mtbc-state-wide-ft": "mtbc-state-ft",
    "mtbc-state-ft-long": "mtbc-state-ft",
    "mtbc-state-ft-rehearse": "mtbc-state-ft",
}
"""Method -> the method it differs from by one change; the report pairs the two, from the same starts."""

BLIND: dict[str, Any] = {"observation": "none", "instruction_dropout": 1.0, "fragment_tokens": "status"}
"""``gen-blind``'s ``raea train`` options on top of the generalist's: the images make only the retrieval
query, and the network sees its task only through the fragments' status information."""

INTERP = 1.5
"""``gen-interp``'s lambda (BENCHMARKS.md: chosen on the training bank so that a training sample's nearest
fragment of another demo gets about half the weight)."""

STATE_INTERP = 3.4
"""The state view's lambda, for ``gen-state-interp`` and ``gen-state-anchor``: the same rule as
:data:`INTERP`, on the training tasks' bank of the state view (``ln 2`` over the median distance of a
training fragment to its task's nearest fragment of another demo, in the bank's distance scale;
``benchmarks/anchor_distances.py``, BENCHMARKS.md)."""

RELATIVE: dict[str, Any] = {**BLIND, "fragment_tokens": "relative"}
"""``gen-rel``'s options: ``gen-blind``'s fragments also show their observation minus the current one."""

FEW: dict[str, Any] = {**RELATIVE, "memory_demos": "1-5"}
"""``gen-few``'s options: ``gen-rel`` trained with a memory as small as a new task's (the N of the
comparison's paper preset reach 10; 1-5 is the range of the target)."""


STATE: dict[str, Any] = {"cameras": "state"}
"""The ``-state`` methods' ``raea train`` option: the simulator state vector in place of the cameras
(``--cameras state``), with a bank of the state view."""

SEES_STATE: dict[str, Any] = {**STATE, "instruction_dropout": 1.0, "fragment_tokens": "relative"}
"""``gen-state``'s options: REGENT's inputs (its own state and the retrieved fragments, no instruction)."""


def on_state(method: str) -> bool:
    """Whether ``method`` (or network kind) sees the simulator state rather than the cameras: its name has
    the word ``state`` (``bc-state``, ``gen-state-interp``)."""
    return "state" in method.split("-")


@dataclass(frozen=True)
class GeneralistPreset:
    """The size of one generalist comparison.

    Attributes:
        train_tasks, heldout_tasks: task sets of the suite (training tasks; held-out, evaluated tasks).
        train_episodes: demos per training task; val_episodes: validation demos per training task.
        wide_episodes: demos per training task of the ``-wide`` network (``mtbc-state-wide``), which
            trains on them in place of ``train_episodes``: the first ``train_episodes`` of them are the
            training set's own (the same episode seeds), the rest are more of the same tasks.
        demos: the N of each held-out task placed in memory, one comparison each.
        train_seeds: training seeds of every trained method.
        rollouts: rollouts per (method, task, N, seed) cell, from the same starts for every method.
        methods: the methods compared (keys of :data:`METHODS`).
        gen: ``raea train`` options of the generalist and of multi-task BC (which adds ``k=0``).
        gen_steps: the generalist's training steps; ft_steps, ft_lr: the brief fine-tune's.
        long_steps: the ``-long`` networks' training steps (``mtbc-state-long``), which ``--gen-steps``
            does not change: the CPU comparison shortens the others to 4,000.
        task_steps: per-task BC / RAEA training steps (and the :data:`LONG_FINE_TUNE` methods').
        rehearse_fraction: the share of each fine-tune batch the :data:`REHEARSED` methods draw from their
            network's training demos.
        fragment_length, stride: the bank's fragments (8 steps every 4: half the retrieved tokens of the
            default 16, which a many-task training run pays for at every step).
        anchor: the anchoring lambda of ``gen-anchor``.
        interp: the interpolation lambda ``gen-interp`` is trained with, and the image
            :data:`ANCHORED` methods' (at inference).
        state_interp: the lambda of ``gen-state-interp`` (trained in), and of ``gen-state-anchor`` and
            the state :data:`ANCHORED` methods (at inference).
        return_steps: steps of the episode return (REGENT's 100-step Meta-World episodes).
        max_steps: rollout step limit (``None`` = the suite's).
        videos: rollout videos per cell.
    """

    train_tasks: str
    heldout_tasks: str
    train_episodes: int
    val_episodes: int
    demos: tuple[int, ...]
    train_seeds: tuple[int, ...]
    rollouts: int
    methods: tuple[str, ...]
    gen: Mapping[str, Any] = field(default_factory=dict)
    wide_episodes: int = 50
    gen_steps: int = 20_000
    long_steps: int = 20_000
    ft_steps: int = 300
    ft_lr: float = 3e-4
    task_steps: int = 1000
    rehearse_fraction: float = 0.5
    fragment_length: int = 8
    stride: int = 4
    anchor: float = 10.0
    interp: float = INTERP
    state_interp: float = STATE_INTERP
    return_steps: int = 100
    max_steps: int | None = None
    videos: int = 1


GENERALIST = {
    "tokens": "pooled",
    "retrieval_scope": "task",
    "instruction_dropout": 0.5,
    "d_model": 128,
    "layers": 2,
    "batch_size": 64,
    "checkpoint_every": 2000,
}
"""The generalist's ``raea train`` options (chosen on training-task validation, BENCHMARKS.md)."""

PRESETS: dict[str, GeneralistPreset] = {
    # one seed, N in {1, 5}, 10 rollouts: a first answer in about two hours on 2 cores
    "quick": GeneralistPreset(
        train_tasks="regent45",
        heldout_tasks="regent5",
        train_episodes=10,
        val_episodes=1,
        wide_episodes=25,
        demos=(1, 5),
        train_seeds=(0,),
        rollouts=10,
        methods=("gen", "gen-instr", "gen-ft", "mtbc", "bc", "play"),
        gen=GENERALIST,
        gen_steps=6000,
        ft_steps=200,
    ),
    # the protocol: N in {1, 3, 5, 10}, 3 seeds, 30 rollouts per task and seed
    "paper": GeneralistPreset(
        train_tasks="regent45",
        heldout_tasks="regent5",
        train_episodes=20,
        val_episodes=2,
        demos=(1, 3, 5, 10),
        train_seeds=(0, 1, 2),
        rollouts=30,
        methods=tuple(m for m in METHODS if m not in ON_REQUEST),
        gen=GENERALIST,
    ),
    # the test suite's end-to-end run on the toy suite
    "smoke": GeneralistPreset(
        train_tasks="smoke-bank",
        heldout_tasks="smoke",
        train_episodes=2,
        val_episodes=1,
        wide_episodes=3,
        demos=(1, 2),
        train_seeds=(0,),
        rollouts=2,
        methods=tuple(METHODS),
        gen={**GENERALIST, "d_model": 32, "layers": 1, "batch_size": 8, "checkpoint_every": 10},
        gen_steps=4,
        long_steps=6,
        ft_steps=2,
        task_steps=3,
        return_steps=5,
        videos=0,
    ),
}


def fine_tune_options(p: GeneralistPreset, method: str, rehearse: Path | None = None) -> dict[str, Any]:
    """``raea train`` options of ``method``'s fine-tune: steps, learning rate, checkpointing and (a
    :data:`REHEARSED` method, which needs ``rehearse``: its network's training demos) the rehearsal."""
    if method in MULTITASK_BC:
        steps = 0
    elif method in LONG_FINE_TUNE:
        steps = p.task_steps
    elif method in REHEARSED:
        steps = round(p.ft_steps / (1.0 - p.rehearse_fraction))
    else:
        steps = p.ft_steps
    options: dict[str, Any] = {"steps": steps, "lr": p.ft_lr, "checkpoint_every": max(steps, 1)}
    if method in REHEARSED:
        if rehearse is None:
            raise ValueError(f"{method} rehearses its network's training demos: give them")
        options |= {"rehearse": rehearse, "rehearse_fraction": p.rehearse_fraction}
    return options


def check_preset(name: str) -> GeneralistPreset:
    if name not in PRESETS:
        raise UserError(
            f"unknown generalist preset {name!r}.{suggest(name, PRESETS)} Known: {', '.join(PRESETS)}"
        )
    return PRESETS[name]
