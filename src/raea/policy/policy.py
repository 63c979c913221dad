"""RAEAPolicy: frozen encoders + policy retriever + policy generator behind a small surface (paper §3).

``forward(batch) -> (loss, info)`` trains the generator on a batch of the contract in
:mod:`raea.policy.batch`; ``select_action(observation) -> action`` runs the whole agent on one
environment observation: encode the cameras and the instruction, retrieve k fragments from the memory
bank (query = instruction + observation at the first frame of an instruction, observation only
afterwards, paper §3.2; or the instruction / the observation only, the run's ``query``), predict a chunk
of H actions, de-normalise, and play them from an action queue (``n_action_steps`` of each chunk; then a
new retrieval and prediction). ``reset()`` starts a new episode; :meth:`RAEAPolicy.new_session` gives an
independent episode state that shares the loaded model (e.g. one per concurrent episode).

A saved policy is a run folder (:mod:`raea.run`): ``model.safetensors``, ``config.json`` (generator
config, embodiment, cameras, image size, encoder identity, the bank's path and identity) and
``stats.json`` (per-embodiment normalisation of the policy's own data; under ``@retrieved``, the bank's
stats, which normalise retrieved fragments).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from raea.errors import UserError
from raea.policy.batch import (
    Sample,
    check_query_mode,
    collate,
    encode_observation,
    gather_retrieved,
    query_inputs,
    video_indices,
)
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.normalize import Normalizer
from raea.policy.persistence import (
    bank_identity,
    load_generator,
    open_retriever,
    reads_memory,
    save_generator,
)
from raea.policy.scope import TaskScope, anchor_chunk, anchor_weight, check_anchor, distance_scale
from raea.run import RunConfig, RunError, read_run_config
from raea.schema import EmbodimentSpec


class RAEAPolicy:
    """The retrieval-augmented agent.

    Args:
        generator: the policy generator.
        normalizer: per-embodiment stats (must cover the target embodiment and the bank's embodiments).
        embodiment: the robot this policy drives.
        cameras: camera names, in the order the generator was trained on.
        encoder: a ``MultiModalEncoder`` holding ``"text"`` and ``"image"`` encoders.
        retriever: a ``raea.bank.Retriever``: required when the generator retrieves (``k >= 1``) or the
            output is anchored (``anchor``; a retrieval-off network may be anchored to a memory).
        run: the run's config (its ``query``, ``instruction`` and ``image_hw`` are read).
        n_action_steps: actions of each predicted chunk that are executed (default: the whole chunk).
        include, exclude: ``raea.bank.Filter`` restrictions on retrieval (e.g. the leakage guard).
        device: where the generator runs (``"cpu"``, ``"cuda"``).
        scope: which fragments a step retrieves from (:data:`raea.policy.scope.SCOPES`; default: the
            run's ``retrieval_scope``, else ``"all"``): ``"task"`` the observation's task only,
            ``"instruction"`` the task inferred from the instruction.
        anchor: REGENT's output anchoring lambda (:func:`raea.policy.scope.anchor_chunk`); default: the
            run's ``anchor``, else off.
    """

    def __init__(
        self,
        generator: RAEAGenerator,
        normalizer: Normalizer,
        embodiment: EmbodimentSpec,
        cameras: list[str],
        encoder: Any,
        retriever: Any | None = None,
        run: RunConfig | None = None,
        n_action_steps: int | None = None,
        include: Any | None = None,
        exclude: Any | None = None,
        device: str = "cpu",
        scope: str | None = None,
        anchor: float | None = None,
    ) -> None:
        c = generator.config
        if c.retrieval and retriever is None:
            raise UserError(f"the generator retrieves k={c.k} fragments but no retriever (bank) was given")
        if len(cameras) != c.n_cameras:
            raise UserError(f"the generator expects {c.n_cameras} cameras, got {len(cameras)}: {cameras}")
        n = c.chunk if n_action_steps is None else n_action_steps
        if not 1 <= n <= c.chunk:
            raise UserError(f"n_action_steps must be in 1..chunk={c.chunk}, got {n_action_steps}")
        if c.video_frames and n != c.video_stride:
            raise UserError(
                f"the generator sees video frames every video_stride={c.video_stride} steps, so it must "
                f"predict that often: n_action_steps must be {c.video_stride}, got {n}"
            )
        normalizer.get("action", embodiment.name)  # missing stats: error now, not mid-episode
        self.run = run if run is not None else RunConfig("raea")
        self.query_mode = check_query_mode(str(self.run.get("query", "both")))
        from raea.encoders.spoken import check_instruction_mode

        self.instruction_mode = check_instruction_mode(str(self.run.get("instruction", "text")))
        self.device = torch.device(device)
        self.generator, self.normalizer, self.embodiment = generator.to(self.device), normalizer, embodiment
        self.cameras, self.encoder, self.retriever = list(cameras), encoder, retriever
        self.n_action_steps, self.include, self.exclude = n, include, exclude
        self.scope: TaskScope | None = None
        if retriever is not None:
            mode = scope if scope is not None else str(self.run.get("retrieval_scope", "all"))
            self.scope = TaskScope(mode, retriever.bank, encoder.encoders["text"], include)
        self.anchor = check_anchor(anchor if anchor is not None else self.run.get("anchor"))
        if self.anchor is not None and self.generator.config.anchored:
            raise UserError(
                f"anchor={self.anchor}: this generator was trained with its output anchored (lambda "
                f"{self.generator.config.anchor_lambda}), which it keeps at inference; do not anchor it again"
            )
        if self.anchor is not None and retriever is None:
            raise UserError(
                f"anchor={self.anchor} pulls the output toward the nearest fragment of a memory, but no "
                "retriever (bank) was given"
            )
        self._anchor_scale: float | None = None
        self.pooled_tokens = self.run.get("tokens", "spatial") == "pooled"
        hw = self.run.get("image_hw")
        self.image_hw: tuple[int, int] | None = None if hw is None else (int(hw[0]), int(hw[1]))
        self._instr_cache: dict[str, np.ndarray] = {}
        self._instr_encoder: Any = None
        self._pc_encoder: Any = None
        generator.eval()  # inference by default; call policy.generator.train() to train through forward()
        self.reset()

    @property
    def config(self) -> RAEAConfig:
        return self.generator.config

    def reset(self) -> None:
        """New episode: empties the action queue; the next query uses instruction + observation."""
        self._queue: list[np.ndarray] = []
        self._last_instruction: str | None = None
        self.last_retrieved: np.ndarray | None = None
        self.retrieved_tasks: list[str] = []  # the task of every fragment retrieved since reset
        self.retrieved_robots: list[str] = []  # ... and its embodiment
        self._step = 0  # steps since reset
        self._pooled: dict[int, np.ndarray] = {}  # step -> pooled (V, 1280) of the frames seen ("video")

    def new_session(self) -> RAEAPolicy:
        """An independent episode state (queue, query state, video history) sharing this policy's loaded
        generator, encoders, retriever and instruction cache; starts reset."""
        other = copy.copy(self)
        other.reset()
        return other

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Behaviour-cloning loss of the generator on a contract batch."""
        return self.generator(batch)

    @torch.inference_mode()
    def select_action(self, observation: Mapping[str, Any]) -> np.ndarray:
        """One raw action ``(action_dim,)`` float32 for an observation dict.

        ``observation``: ``{"images": {camera: (H, W, 3) uint8}, "proprio": (proprio_dim,),
        "instruction": str, ...}``; a policy of the state view reads ``"state"`` in place of the images.
        """
        instruction = str(observation.get("instruction") or "")
        if not instruction:
            raise UserError("observation needs a non-empty 'instruction' string")
        if instruction != self._last_instruction:
            self._queue = []  # a new instruction: re-query with instruction + observation
        if not self._queue:
            first = instruction != self._last_instruction
            chunk = self.predict_chunk(observation, instruction, first_frame=first)
            self._queue = list(chunk[: self.n_action_steps])
            self._last_instruction = instruction
        self._step += 1
        return self._queue.pop(0)

    def needs_observation(self) -> bool:
        """True iff the next :meth:`select_action` call reads ``observation["images"]``.

        That is when the action queue is empty (after :meth:`reset` and every ``n_action_steps``
        actions): a new chunk is predicted from the observation. A changed instruction also empties the
        queue, but the policy cannot foresee it, so this answers for an unchanged instruction; a caller
        that changes the instruction mid-episode must pass rendered images with it. The evaluation
        harness renders the cameras only for the steps where this is True.
        """
        return not self._queue

    def _instruction_vector(self, instruction: str) -> np.ndarray:
        vec = self._instr_cache.get(instruction)
        if vec is None:
            if self._instr_encoder is None:
                from raea.encoders.spoken import InstructionEncoder

                self._instr_encoder = InstructionEncoder(self.instruction_mode, self.encoder.encoders["text"])
            vec = self._instr_encoder.encode([instruction])[0]
            self._instr_cache[instruction] = vec
        return vec

    def _observation_features(self, observation: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        pooled, tokens = encode_observation(self.encoder, self.cameras, observation, self.image_hw)
        if self.pooled_tokens:  # a run trained on each camera's pooled vector as its one token
            tokens = pooled[:, None, :]
        return pooled, tokens

    @torch.inference_mode()
    def predict_chunk(
        self, observation: Mapping[str, Any], instruction: str, first_frame: bool
    ) -> np.ndarray:
        """Raw action chunk ``(H, action_dim)`` for one observation.

        ``first_frame``: query the memory with instruction + observation (an episode's or an
        instruction's first frame) rather than the observation alone (with the run's ``query`` "both").
        """
        c = self.config
        pooled, tokens = self._observation_features(observation)
        instr = self._instruction_vector(instruction)
        proprio, pmask = self.embodiment.pad_proprio(np.asarray(observation["proprio"], np.float32))
        emb = self.embodiment.name
        sample = Sample(
            embodiment=emb,
            tokens=tokens,
            instr=instr,
            proprio=proprio,
            proprio_mask=pmask,
            pointcloud=self._pointcloud_tokens(observation) if c.use_pointcloud else None,
            video=self._video(pooled) if c.video_frames else None,
            query_obs=pooled.mean(axis=0),
        )
        retrieved = None
        if self.retriever is not None and (c.retrieval or self.anchor is not None):
            include = self.scope.include(observation, instruction) if self.scope is not None else self.include
            ids = self._search(instr, pooled.mean(axis=0), first_frame, include)
            if c.retrieval:
                anchor = self.normalizer if c.anchored else None
                retrieved = gather_retrieved(
                    self.retriever.bank, ids, self.normalizer.retrieved(), self.embodiment.name, anchor
                )
        batch = {k: v.to(self.device) for k, v in collate([sample], c, self.normalizer, retrieved).items()}
        pred = self.generator.predict(batch)[0].cpu().numpy()  # (H, 9) normalised
        _, amask = self.embodiment.pad_action(np.zeros(self.embodiment.action_dim, np.float32))
        raw = self.normalizer.denormalize("action", np.where(amask, pred, 0.0), emb)
        if self.anchor is not None:
            raw = self._anchored(raw, pooled.mean(axis=0))
        return self.embodiment.unpad_action(raw).astype(np.float32)

    def _anchored(self, raw: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``raw`` ``(H, 9)`` pulled toward the nearest retrieved fragment's actions (REGENT's rule), by how
        close the observation ``obs`` (pooled, camera mean) is to the fragment's."""
        assert self.retriever is not None and self.anchor is not None and self.last_retrieved is not None
        nearest = int(self.last_retrieved[0])
        if nearest < 0:
            return raw
        pay = self.retriever.bank.payload(np.asarray([nearest]))
        if str(pay["embodiment"][0]) != self.embodiment.name:
            return raw  # another robot's actions are not this robot's commands
        if self._anchor_scale is None:
            self._anchor_scale = distance_scale(self.retriever.bank)
        theirs = pay["obs_vec"][0]
        cos = float(obs @ theirs / max(float(np.linalg.norm(obs) * np.linalg.norm(theirs)), 1e-12))
        weight = anchor_weight(1.0 - cos, self.anchor, self._anchor_scale)
        return anchor_chunk(raw, pay["actions"][0], pay["step_mask"][0], weight)

    def _pointcloud_tokens(self, observation: Mapping[str, Any]) -> np.ndarray:
        cloud = observation.get("pointcloud")
        if cloud is None:
            raise UserError(
                "the policy was trained with point clouds (observation image+pointcloud) but the observation "
                f"has no 'pointcloud'; it has {sorted(observation)} (build the env with pointcloud=True)"
            )
        if self._pc_encoder is None:
            from raea.encoders.pointcloud import PointCloudConfig, PointCloudEncoder

            cfg = PointCloudConfig(bounds=self.pointcloud_bounds)
            self._pc_encoder = PointCloudEncoder(self.encoder.encoders["image"], cfg)
        return np.asarray(self._pc_encoder.encode_views([np.asarray(cloud, np.float32)])[0], np.float32)

    @property
    def pointcloud_bounds(self) -> Any:
        """The workspace box the run's point-cloud encoder renders (``None`` if it sees no point cloud)."""
        if not self.config.use_pointcloud:
            return None
        bounds = self.run.get("pointcloud_bounds")
        if bounds is None:  # the suite's workspace, which training used
            from raea.sim.base import get_suite

            if self.run.suite is None:
                raise RunError(
                    f"{self.run.path}: a point-cloud run must record pointcloud_bounds or its suite"
                )
            bounds = get_suite(self.run.suite).pointcloud_bounds
        return _bounds(bounds)

    def _video(self, pooled: np.ndarray) -> np.ndarray:
        """``(F, V, 1280)``: the pooled vectors of the frames ``j * video_stride`` steps back, as in training
        (:func:`raea.policy.batch.video_indices`); a step never seen takes the latest frame seen before it."""
        c = self.config
        self._pooled[self._step] = pooled
        seen = np.asarray(sorted(self._pooled))
        past = [
            seen[max(0, int(np.searchsorted(seen, i, side="right")) - 1)]
            for i in video_indices(self._step, c.video_frames, c.video_stride)
        ]
        return np.stack([self._pooled[int(i)] for i in past])

    def _search(
        self, instr: np.ndarray, obs: np.ndarray, first_frame: bool, include: Any | None
    ) -> np.ndarray:
        """The ids ``(1, k)`` of this step's retrieved fragments (``include``: its retrieval filter; -1 pads),
        kept as :attr:`last_retrieved` with their tasks and robots."""
        assert self.retriever is not None
        inputs = query_inputs(self.query_mode, instr[None], obs[None], np.asarray([first_frame]))
        query = self.retriever.query_vectors(**inputs)
        _, ids = self.retriever.retrieve(query, include=include, exclude=self.exclude)
        self.last_retrieved = ids[0]
        pay = self.retriever.bank.payload(ids[0][ids[0] >= 0])
        self.retrieved_tasks += [str(t) for t in pay["task"]]
        self.retrieved_robots += [str(e) for e in pay["embodiment"]]
        return ids

    # ------------------------------------------------------------------------------------------------
    # persistence

    def save_pretrained(self, folder: str | Path) -> None:
        """Writes model.safetensors, config.json (with the bank's path and identity) and stats.json."""
        run = self.run.with_updates(
            cameras=tuple(self.cameras),
            embodiment=self.embodiment.to_dict(),
            encoder_identity=json.loads(json.dumps(self.encoder.identity())),
            n_action_steps=self.n_action_steps,
            retrieval=self.config.retrieval,
        )
        if self.retriever is not None:
            run = run.with_updates(
                bank_path=Path(self.retriever.bank.root).resolve(),
                bank_identity=bank_identity(self.retriever.bank),
            )
        save_generator(folder, self.generator, self.normalizer, run)

    @classmethod
    def from_pretrained(cls, folder: str | Path, **kwargs: Any) -> RAEAPolicy:
        """Loads a saved policy from its run folder (see :meth:`from_run` for the options), after checking
        its files against the checksums its config records (:func:`raea.run.check_run`)."""
        from raea.run import check_run

        run = read_run_config(folder)
        check_run(run)
        return cls.from_run(run, **kwargs)

    @classmethod
    def from_run(
        cls,
        run: RunConfig,
        bank: str | Path | Any | None = None,
        encoder: Any | None = None,
        device: str = "cpu",
        **kwargs: Any,
    ) -> RAEAPolicy:
        """Loads the policy of a run; ``bank`` (path or ``MemoryBank``) overrides the run's ``bank_path``.

        ``encoder`` defaults to the frozen encoders of the saved identity; its identity must equal the
        saved one. Extra keyword arguments go to the constructor (e.g. ``exclude``, ``n_action_steps``).

        Raises:
            RunError: the run's files are missing, corrupt or inconsistent, or its bank cannot be opened.
        """
        generator, normalizer = load_generator(run)
        saved = run.get("encoder_identity") or {}
        if encoder is None:
            from raea.encoders import encoders_for

            encoder = encoders_for(saved or None)
        mine = json.loads(json.dumps(encoder.identity()))
        if saved and mine != saved:
            raise RunError(f"{run.path}: the policy was trained with encoders {saved}, but got {mine}")
        retriever = open_retriever(run, bank, encoder) if reads_memory(run) else None
        embodiment = run.embodiment
        if embodiment is None:
            raise RunError(f"{run.path}: lacks the field 'embodiment' that a 'raea' run needs")
        return cls(
            generator,
            normalizer,
            embodiment,
            list(run.cameras),
            encoder,
            retriever,
            run=run,
            n_action_steps=kwargs.pop("n_action_steps", run.get("n_action_steps")),
            device=device,
            **kwargs,
        )


def _bounds(value: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    lo, hi = value
    return (float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1]), float(hi[2]))
