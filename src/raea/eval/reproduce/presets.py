"""What a reproduction runs: the methods (how each is trained) and the presets (how big the run is).

Methods are the paper's RAEA, the same network with retrieval off (``bc``), the baselines (``mlp``,
``vinn``) and the ablations of paper Tables 2-3. A :class:`Preset` names its tasks by task set, so the
same preset runs on any suite whose :class:`~raea.sim.base.SuiteSpec` has those task sets.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from raea.errors import UserError, suggest


@dataclass(frozen=True)
class Method:
    """How one method is trained.

    Attributes:
        stage: ``"train"`` (the RAEA generator, ``raea train``), ``"mlp"`` or ``"vinn"`` (``raea baseline``).
        bank: it retrieves from the reproduction's memory bank.
        train: ``TrainCmd`` fields it sets (e.g. ``{"k": 0}``, ``{"status": "no_proprio"}``).
        note: what it changes against ``raea`` (the report's legend).
        robots: that bank also holds every other registered robot's demos (paper Table 4's "all
            embodiments"; the evaluated robot's own bank tasks as for ``raea``).
    """

    stage: str
    bank: bool = False
    train: Mapping[str, Any] = field(default_factory=dict)
    note: str = ""
    robots: bool = False

    @property
    def pointcloud(self) -> bool:
        """Whether it observes point clouds, so its demos must hold them."""
        return "pointcloud" in str(self.train.get("observation", ""))


METHODS: dict[str, Method] = {
    "raea": Method(
        "train",
        bank=True,
        note="query: instruction + observation at the first frame, then observation (the paper's rule); "
        "instruction: text; observation: image",
    ),
    "bc": Method("train", train={"k": 0}, note="retrieval off; observation: image"),
    # paper Table 4: a bank of every robot against the evaluated robot's own
    "raea-all-robots": Method(
        "train",
        bank=True,
        robots=True,
        note="bank: the evaluated robot's other tasks and every task of the other simulators' robots",
    ),
    "mlp": Method("mlp"),
    # paper Table 1: the pretrained-feature baseline with the point cloud beside its image features
    "mlp-obs-pointcloud": Method(
        "mlp",
        train={"observation": "image+pointcloud"},
        note="the MLP baseline, observation: image + point cloud (the same depth-view vectors)",
    ),
    "vinn": Method("vinn"),
    # paper Table 3: what the retrieved policies carry
    "raea-no-proprio": Method(
        "train", bank=True, train={"status": "no_proprio"}, note="retrieved fragments without proprioception"
    ),
    "raea-no-action-proprio": Method(
        "train",
        bank=True,
        train={"status": "no_action_proprio"},
        note="retrieved fragments without actions and proprioception",
    ),
    # paper Table 2: which inputs form the retrieval query
    "raea-query-text": Method(
        "train", bank=True, train={"query": "text"}, note="query: the instruction at every step"
    ),
    "raea-query-image": Method(
        "train", bank=True, train={"query": "image"}, note="query: the observation at every step"
    ),
    # ... which modality carries the instruction (spoken by espeak-ng, heard by whisper)
    "raea-instr-text-audio": Method(
        "train",
        bank=True,
        train={"instruction": "text+audio"},
        note="instruction: text + audio (espeak-ng speech heard by whisper tiny.en)",
    ),
    "raea-instr-audio": Method(
        "train", bank=True, train={"instruction": "audio"}, note="instruction: audio only"
    ),
    # ... what the main branch observes besides the camera images
    "raea-obs-pointcloud": Method(
        "train",
        bank=True,
        train={"observation": "image+pointcloud"},
        note="observation: image + point cloud (fused from the cameras' depth; 3 depth-view tokens)",
    ),
    "raea-obs-video": Method(
        "train",
        bank=True,
        train={"observation": "image+video"},
        note="observation: image + video (pooled vectors of the 4 frames 4, 8, 12, 16 steps back)",
    ),
    # ... and the same observations without retrieval: does retrieval help once the policy sees more?
    "bc-obs-pointcloud": Method(
        "train",
        train={"k": 0, "observation": "image+pointcloud"},
        note="retrieval off; observation: image + point cloud",
    ),
    "bc-obs-video": Method(
        "train",
        train={"k": 0, "observation": "image+video"},
        note="retrieval off; observation: image + video",
    ),
}
"""Method label -> how it is trained."""

METHOD_NOTES: dict[str, str] = {name: m.note for name, m in METHODS.items() if m.note}
"""What each method changes against ``raea`` (the report's legend)."""

MAIN_METHODS = ("raea", "bc", "mlp", "vinn")
ABLATIONS = {
    "status": ("raea", "raea-no-proprio", "raea-no-action-proprio"),
    "modality": ("raea", "raea-query-text", "raea-query-image", "raea-instr-text-audio", "raea-instr-audio"),
    "observation": (
        "raea",
        "bc",
        "mlp",
        "raea-obs-pointcloud",
        "bc-obs-pointcloud",
        "mlp-obs-pointcloud",
        "raea-obs-video",
        "bc-obs-video",
    ),
}


def check_method(name: str) -> Method:
    """The method called ``name``; a :class:`~raea.errors.UserError` with a close match otherwise."""
    if name not in METHODS:
        raise UserError(f"unknown method {name!r}.{suggest(name, METHODS)} Known: {', '.join(METHODS)}")
    return METHODS[name]


@dataclass(frozen=True)
class Preset:
    """The size of one reproduction.

    Attributes:
        tasks: the evaluated tasks, as a task set of the suite (``""`` = the suite's evaluation set); a
            suite without that task set takes the first task of its evaluation set.
        demos: target demonstrations per task, one training set each.
        train_seeds: training seeds per (task, demos, method).
        rollouts: evaluation rollouts per cell.
        bank_tasks: the task set whose demos fill the bank (``""`` = every task not evaluated); a suite
            without it takes every task not evaluated.
        bank_episodes: demos per bank task.
        methods: methods trained and evaluated.
        ablations: ablation methods, trained at the smallest demo count only.
        ablation_seeds: how many of ``train_seeds`` the ablations use (0 = all).
        steps: training steps override (``None`` = each trainer's default).
        n_cameras: how many of the suite's default cameras the policies see.
        size: image size (``None`` = the suite's).
        max_steps: rollout step limit (``None`` = the suite's).
        train: ``TrainCmd`` fields every ``raea train`` run gets.
    """

    tasks: str
    demos: tuple[int, ...]
    train_seeds: tuple[int, ...]
    rollouts: int
    bank_tasks: str
    bank_episodes: int
    methods: tuple[str, ...]
    ablations: tuple[str, ...] = ()
    ablation_seeds: int = 0
    steps: int | None = None
    n_cameras: int = 2
    size: int | None = None
    max_steps: int | None = None
    train: Mapping[str, Any] = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    # one task, 10 demos, one seed: the README's main command, ~5 min
    "quick": Preset(
        tasks="quick",
        demos=(10,),
        train_seeds=(0,),
        rollouts=10,
        bank_tasks="quick-bank",
        bank_episodes=5,
        methods=("raea", "bc"),
        steps=1000,
    ),
    # the evaluation tasks at 10 demos, one seed: a first answer to "does retrieval help?"
    "pilot": Preset(
        tasks="",
        demos=(10,),
        train_seeds=(0,),
        rollouts=10,
        bank_tasks="",
        bank_episodes=5,
        methods=("raea", "bc"),
        steps=1000,
    ),
    # the test suite's end-to-end run: every stage, as small as it gets
    "smoke": Preset(
        tasks="smoke",
        demos=(2,),
        train_seeds=(0,),
        rollouts=2,
        bank_tasks="smoke-bank",
        bank_episodes=2,
        methods=("raea", "bc"),
        steps=4,
        n_cameras=1,
        size=64,
        max_steps=40,
        train={"threads": 1, "batch_size": 8, "checkpoint_every": 2},
    ),
    "paper": Preset(
        tasks="",
        demos=(10, 25),
        train_seeds=(0, 1, 2, 3, 4),
        rollouts=30,
        bank_tasks="",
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


def check_preset(name: str) -> Preset:
    """The preset called ``name``; a :class:`~raea.errors.UserError` with a close match otherwise."""
    if name not in PRESETS:
        raise UserError(f"unknown --preset {name!r}.{suggest(name, PRESETS)} Known: {', '.join(PRESETS)}")
    return PRESETS[name]
