"""Retrieve-and-play: execute the actions of the nearest fragment the memory bank returns (REGENT's
non-parametric baseline, with raea's own bank and retriever).

Every ``n_action_steps`` steps the observation (its cameras' pooled vectors, as the bank encodes a
fragment's keyframe) queries the bank, restricted by the retrieval scope (:mod:`raea.policy.scope`: the
observation's task, or the task inferred from the instruction), with the diversity rule off; the policy
then plays that fragment's first ``n_action_steps`` recorded actions. No parameter is learned: what it
achieves is what the memory alone carries.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from raea.errors import UserError
from raea.run import RunConfig, RunError, write_run_config
from raea.schema import STATE_VIEW

POLICY_TYPE = "play"


def build_play(
    bank: str | Path,
    demos: str | Path,
    out: str | Path,
    *,
    scope: str = "task",
    n_action_steps: int = 4,
    seed: int = 0,
) -> Path:
    """Writes a retrieve-and-play run folder (``config.json`` only) over ``bank``.

    ``demos`` are the target demonstrations placed in the bank: they name the run's tasks, its demo count,
    its robot and its suite (its evaluation cells' key), and their images' size.

    Raises:
        UserError: the bank or the demos cannot be opened, or holds none of the demos' tasks.
    """
    from raea.bank import MemoryBank
    from raea.datasets import environment_state_dim, open_dataset
    from raea.policy.persistence import bank_identity
    from raea.policy.scope import check_scope
    from raea.sim.base import suite_names

    check_scope(scope, "--scope")
    if not 1 <= n_action_steps <= 64:
        raise UserError(f"--n-action-steps must be in 1..64, got {n_action_steps}")
    memory = MemoryBank.open(bank)
    if n_action_steps > memory.fragment_length:
        raise UserError(
            f"--n-action-steps {n_action_steps} is longer than the bank's fragments ({memory.fragment_length} steps)"
        )
    dataset = open_dataset(demos)
    if len(dataset) == 0:
        raise UserError(f"--demos {str(demos)!r} holds no episodes")
    tasks = sorted({str(dataset.episode_meta(i)["task"]) for i in range(len(dataset))})
    missing = sorted(set(tasks) - set(memory.column("task").tolist()))
    if missing:
        raise UserError(
            f"the bank {str(bank)!r} holds no fragment of the demos' task(s) {missing}; bank add them"
        )
    cameras = list(memory.manifest["cameras"])
    shape: Any = None
    if cameras == [STATE_VIEW]:  # the state view renders nothing: the default size stands
        environment_state_dim(dataset)  # the demos must hold the state the bank encodes
        shape = [RunConfig.image_size] * 2
    else:
        shape = dataset.features.get(f"observation.images.{cameras[0]}", {}).get("shape")
    if not shape:
        raise UserError(f"--demos {str(demos)!r} have no camera {cameras[0]!r}, which the bank encodes")
    run = RunConfig(
        POLICY_TYPE,
        method=POLICY_TYPE,
        suite=dataset.source if dataset.source in suite_names() else None,
        cameras=tuple(cameras),
        image_size=int(shape[0]),
        train_tasks=tuple(tasks),
        num_demos=len(dataset) // len(tasks),
        seed=seed,
        demos_path=Path(demos).resolve(),
        bank_path=Path(bank).resolve(),
        extra={
            "embodiment": dataset.embodiment.to_dict(),
            "encoder_identity": json.loads(json.dumps(memory.manifest["encoder"])),
            "bank_identity": bank_identity(memory),
            "retrieval_scope": scope,
            "memory_tasks": tasks,
            "n_action_steps": n_action_steps,
            "image_hw": None if cameras == [STATE_VIEW] else [int(shape[0]), int(shape[1])],
        },
    )
    write_run_config(out, run)
    return Path(out)


class RetrievePlayPolicy:
    """Plays the nearest retrieved fragment's actions (the :class:`~raea.run.Policy` contract)."""

    def __init__(self, run: RunConfig, bank: Any | None = None, encoder: Any | None = None) -> None:
        from raea.bank import MemoryBank, Retriever, RetrieverConfig
        from raea.encoders import encoders_for
        from raea.policy.scope import TaskScope

        if run.bank_path is None and bank is None:
            raise RunError(f"{run.path}: a retrieve-and-play run needs its bank_path")
        embodiment = run.embodiment
        if embodiment is None:
            raise RunError(f"{run.path}: lacks the field 'embodiment'")
        memory = bank if bank is not None and not isinstance(bank, str | Path) else None
        if memory is None:
            path = Path(bank if bank is not None else run.bank_path)  # type: ignore[arg-type]
            if not path.exists():
                raise RunError(f"{run.path}: memory bank {str(path)!r} does not exist")
            memory = MemoryBank.open(path)
        self.encoder = encoder if encoder is not None else encoders_for(run.require("encoder_identity"))
        self.retriever = Retriever(memory, self.encoder, RetrieverConfig(k=1, diversity_threshold=None))
        self.scope = TaskScope(str(run.get("retrieval_scope", "task")), memory, self.encoder.encoders["text"])
        self.embodiment, self.cameras = embodiment, list(run.cameras)
        self.n_action_steps = int(run.get("n_action_steps", 4))
        hw = run.get("image_hw")
        self.image_hw = None if hw is None else (int(hw[0]), int(hw[1]))
        self.reset()

    def reset(self) -> None:
        self._queue: list[np.ndarray] = []
        self.retrieved_tasks: list[str] = []

    def needs_observation(self) -> bool:
        """True iff the next action comes from a new retrieval (which reads the cameras)."""
        return not self._queue

    def select_action(self, observation: Mapping[str, Any]) -> np.ndarray:
        if not self._queue:
            self._queue = self._play(observation)
        return self._queue.pop(0)

    def _play(self, observation: Mapping[str, Any]) -> list[np.ndarray]:
        from raea.policy.batch import encode_observation

        pooled, _ = encode_observation(self.encoder, self.cameras, observation, self.image_hw)
        include = self.scope.include(observation, str(observation.get("instruction") or ""))
        _, ids = self.retriever.retrieve({"obs_vec": pooled.mean(axis=0)[None]}, include=include)
        if ids[0, 0] < 0:
            raise UserError(f"the memory bank holds no fragment to play (retrieval filter {include})")
        pay = self.retriever.bank.payload(ids[0, :1])
        self.retrieved_tasks.append(str(pay["task"][0]))
        steps = np.flatnonzero(pay["step_mask"][0])[: self.n_action_steps]
        return [self.embodiment.unpad_action(pay["actions"][0, s]).astype(np.float32) for s in steps]
