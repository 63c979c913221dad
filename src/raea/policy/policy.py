"""RAEAPolicy: frozen encoders + policy retriever + policy generator behind a small surface (paper §3).

``forward(batch) -> (loss, info)`` trains the generator on a batch in the contract of
:mod:`raea.policy.modeling_raea`; ``select_action(observation) -> action`` runs the whole agent on one
environment observation: encode the cameras and the instruction, retrieve k fragments from the memory
bank (query = instruction + observation at the first frame of an instruction, observation only
afterwards, paper §3.2; or the instruction / the observation only, config.json ``query``), predict a chunk of H actions, de-normalise, and play them from an action queue
(``n_action_steps`` of each chunk; then a new retrieval and prediction). ``reset()`` starts a new episode.

A saved policy is a folder: ``model.safetensors``, ``config.json`` (generator config, embodiment, cameras,
image size, encoder identity, the bank's path and identity, the eval harness's fields) and ``stats.json``
(per-embodiment normalisation of the policy's own data; under ``@retrieved``, the bank's stats, which
normalise retrieved fragments).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from raea.atomic import atomic_path, write_json_atomic
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.normalize import Normalizer
from raea.schema import EmbodimentSpec

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
STATS_FILE = "stats.json"


def save_generator(
    folder: str | Path, generator: RAEAGenerator, normalizer: Normalizer, meta: Mapping
) -> None:
    """Writes model.safetensors, stats.json and config.json (``meta`` + the generator config) atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / MODEL_FILE) as tmp:
        save_file({k: v.contiguous() for k, v in generator.state_dict().items()}, str(tmp))
    normalizer.save(folder / STATS_FILE)
    write_json_atomic(
        folder / CONFIG_FILE, {**meta, "policy_type": "raea", "generator": generator.config.to_dict()}
    )


def load_generator(folder: str | Path) -> tuple[RAEAGenerator, Normalizer, dict]:
    """Inverse of :func:`save_generator`: (generator in eval mode, normalizer, config dict)."""
    folder = Path(folder)
    for name in (MODEL_FILE, CONFIG_FILE, STATS_FILE):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"RAEA policy folder {str(folder)!r} has no {name}")
    meta = json.loads((folder / CONFIG_FILE).read_text())
    if meta.get("policy_type") != "raea":
        raise ValueError(f"{folder / CONFIG_FILE}: policy_type is {meta.get('policy_type')!r}, not 'raea'")
    generator = RAEAGenerator(RAEAConfig.from_dict(meta["generator"]))
    generator.load_state_dict(load_file(str(folder / MODEL_FILE)))
    return generator.eval(), Normalizer.load(folder / STATS_FILE), meta


class RAEAPolicy:
    """The retrieval-augmented agent.

    Args:
        generator: the policy generator.
        normalizer: per-embodiment stats (must cover the target embodiment and the bank's embodiments).
        embodiment: the robot this policy drives.
        cameras: camera names, in the order the generator was trained on.
        encoder: a ``MultiModalEncoder`` holding ``"text"`` and ``"image"`` encoders.
        retriever: a ``raea.bank.Retriever`` (``None`` iff ``generator.config.k == 0``).
        meta: the rest of config.json (kept for :meth:`save_pretrained`).
        n_action_steps: actions of each predicted chunk that are executed (default: the whole chunk).
        include, exclude: ``raea.bank.Filter`` restrictions on retrieval (e.g. the leakage guard).
    """

    def __init__(
        self,
        generator: RAEAGenerator,
        normalizer: Normalizer,
        embodiment: EmbodimentSpec,
        cameras: list[str],
        encoder: Any,
        retriever: Any | None = None,
        meta: Mapping | None = None,
        n_action_steps: int | None = None,
        include: Any | None = None,
        exclude: Any | None = None,
    ) -> None:
        c = generator.config
        if c.retrieval and retriever is None:
            raise ValueError(f"the generator retrieves k={c.k} fragments but no retriever (bank) was given")
        if len(cameras) != c.n_cameras:
            raise ValueError(f"the generator expects {c.n_cameras} cameras, got {len(cameras)}: {cameras}")
        n = c.chunk if n_action_steps is None else n_action_steps
        if not 1 <= n <= c.chunk:
            raise ValueError(f"n_action_steps must be in 1..chunk={c.chunk}, got {n_action_steps}")
        if c.video_frames and n != c.video_stride:
            raise ValueError(
                f"the generator sees video frames every video_stride={c.video_stride} steps, so it must "
                f"predict that often: n_action_steps must be {c.video_stride}, got {n}"
            )
        normalizer.get("action", embodiment.name)  # missing stats: error now, not mid-episode
        self.generator, self.normalizer, self.embodiment = generator, normalizer, embodiment
        self.cameras, self.encoder, self.retriever = list(cameras), encoder, retriever
        self.meta = dict(meta or {})
        self.n_action_steps, self.include, self.exclude = n, include, exclude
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
        self._step = 0  # steps since reset
        self._pooled: dict[int, np.ndarray] = {}  # step -> pooled (V, 1280) of the frames seen ("video")

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Behaviour-cloning loss of the generator on a contract batch."""
        return self.generator(batch)

    @torch.no_grad()
    def select_action(self, observation: Mapping[str, Any]) -> np.ndarray:
        """One raw action ``(action_dim,)`` float32 for a Meta-World-style observation dict.

        ``observation``: ``{"images": {camera: (H, W, 3) uint8}, "proprio": (proprio_dim,),
        "instruction": str, ...}``.
        """
        instruction = str(observation.get("instruction") or "")
        if not instruction:
            raise ValueError("observation needs a non-empty 'instruction' string")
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

    @property
    def instruction_mode(self) -> str:
        """The instruction modality the run was trained with (config.json ``instruction``; default ``"text"``)."""
        return str(self.meta.get("instruction", "text"))

    def _instruction_vector(self, instruction: str) -> np.ndarray:
        vec = self._instr_cache.get(instruction)
        if vec is None:
            if self._instr_encoder is None:
                from raea.encoders.spoken import InstructionEncoder

                self._instr_encoder = InstructionEncoder(self.instruction_mode, self.encoder.encoders["text"])
            vec = self._instr_encoder.encode([instruction])[0]
            self._instr_cache[instruction] = vec
        return vec

    def _observation_features(self, images: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"observation lacks camera(s) {missing}; it has {sorted(images)}")
        frames = [np.asarray(images[c], np.uint8) for c in self.cameras]
        size = self.meta.get("image_hw")
        if size is not None:
            frames = [_resize(f, (int(size[0]), int(size[1]))) for f in frames]
        image = self.encoder.encoders["image"]
        if len({f.shape for f in frames}) == 1:
            pooled, tokens = image.encode_tokens(np.stack(frames))  # (V, 1280), (V, N, 1280)
        else:
            parts = [image.encode_tokens(f[None]) for f in frames]
            pooled = np.concatenate([p for p, _ in parts])
            tokens = np.concatenate([t for _, t in parts])
        return np.asarray(pooled, np.float32), np.asarray(tokens, np.float32)

    @torch.no_grad()
    def predict_chunk(
        self, observation: Mapping[str, Any], instruction: str, first_frame: bool
    ) -> np.ndarray:
        """Raw action chunk ``(H, action_dim)`` for one observation."""
        pooled, tokens = self._observation_features(observation["images"])
        instr = self._instruction_vector(instruction)
        proprio, pmask = self.embodiment.pad_proprio(np.asarray(observation["proprio"], np.float32))
        emb = self.embodiment.name
        _, amask = self.embodiment.pad_action(np.zeros(self.embodiment.action_dim, np.float32))
        batch = {
            "obs_tokens": tokens[None],
            "instr_vec": instr[None],
            "proprio": self.normalizer.normalize("proprio", proprio, emb)[None],
            "proprio_mask": pmask[None],
        }
        if self.config.use_pointcloud:
            batch["pc_tokens"] = self._pointcloud_tokens(observation)[None]
        if self.config.video_frames:
            batch["video_vec"] = self._video(pooled)[None]
        if self.config.retrieval:
            batch.update(self._retrieve(instr, pooled.mean(axis=0), first_frame))
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
        pred = self.generator.predict(tensors)[0].numpy()  # (H, 9) normalised
        raw = self.normalizer.denormalize("action", np.where(amask, pred, 0.0), emb)
        return self.embodiment.unpad_action(raw).astype(np.float32)

    def _pointcloud_tokens(self, observation: Mapping[str, Any]) -> np.ndarray:
        cloud = observation.get("pointcloud")
        if cloud is None:
            raise ValueError(
                "the policy was trained with point clouds (observation image+pointcloud) but the observation "
                f"has no 'pointcloud'; it has {sorted(observation)} (build the env with pointcloud=True)"
            )
        if self._pc_encoder is None:
            from raea.encoders.pointcloud import PointCloudEncoder

            self._pc_encoder = PointCloudEncoder(self.encoder.encoders["image"])
        return np.asarray(self._pc_encoder.encode_views([np.asarray(cloud, np.float32)])[0], np.float32)

    def _video(self, pooled: np.ndarray) -> np.ndarray:
        """``(F, V, 1280)``: the pooled vectors of the frames ``j * video_stride`` steps back, as in training
        (:func:`raea.train.data.video_indices`); a step never seen takes the latest frame seen before it."""
        from raea.train.data import video_indices

        c = self.config
        self._pooled[self._step] = pooled
        seen = np.asarray(sorted(self._pooled))
        past = [
            seen[max(0, int(np.searchsorted(seen, i, side="right")) - 1)]
            for i in video_indices(self._step, c.video_frames, c.video_stride)
        ]
        return np.stack([self._pooled[int(i)] for i in past])

    @property
    def query_mode(self) -> str:
        """The retrieval query the run was trained with (config.json ``query``; older runs: ``"both"``).

        ``"both"``: instruction + observation at an instruction's first frame, observation afterwards;
        ``"text"``: the instruction at every prediction; ``"image"``: the observation at every prediction.
        """
        return str(self.meta.get("query", "both"))

    def _retrieve(self, instr: np.ndarray, obs: np.ndarray, first_frame: bool) -> dict[str, np.ndarray]:
        from raea.train.data import gather_retrieved, query_inputs

        assert self.retriever is not None
        inputs = query_inputs(self.query_mode, instr[None], obs[None], np.asarray([first_frame]))
        query = self.retriever.query_vectors(**inputs)
        _, ids = self.retriever.retrieve(query, include=self.include, exclude=self.exclude)
        self.last_retrieved = ids[0]
        return gather_retrieved(self.retriever.bank, ids, self.normalizer.retrieved(), self.embodiment.name)

    # ------------------------------------------------------------------------------------------------
    # persistence

    def save_pretrained(self, folder: str | Path) -> None:
        """Writes model.safetensors, config.json (with the bank's path and identity) and stats.json."""
        meta = dict(self.meta)
        meta.update(
            embodiment=self.embodiment.to_dict(),
            cameras=self.cameras,
            encoder_identity=json.loads(json.dumps(self.encoder.identity())),
            n_action_steps=self.n_action_steps,
            retrieval=self.config.retrieval,
        )
        if self.retriever is not None:
            meta.update(
                bank_path=str(Path(self.retriever.bank.root).resolve()),
                bank_identity=bank_identity(self.retriever.bank),
            )
        save_generator(folder, self.generator, self.normalizer, meta)

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        bank: str | Path | Any | None = None,
        encoder: Any | None = None,
        **kwargs: Any,
    ) -> RAEAPolicy:
        """Loads a saved policy; ``bank`` (path or ``MemoryBank``) overrides config.json's ``bank_path``.

        ``encoder`` defaults to ``raea.encoders.load_encoders`` with the saved dim and seed; its identity
        must equal the saved one. Extra keyword arguments go to the constructor (e.g. ``exclude``).
        """
        generator, normalizer, meta = load_generator(folder)
        saved = meta.get("encoder_identity") or {}
        if encoder is None:
            from raea.encoders import load_encoders

            encoder = load_encoders(
                ("text", "image"), dim=int(saved.get("dim", 512)), seed=int(saved.get("seed", 0))
            )
        mine = json.loads(json.dumps(encoder.identity()))
        if saved and mine != saved:
            raise ValueError(f"{folder}: the policy was trained with encoders {saved}, but got {mine}")
        from raea.encoders.spoken import INSTRUCTION_MODES
        from raea.policy.configuration_raea import _choice
        from raea.train.data import QUERY_MODES

        config_path = Path(folder) / CONFIG_FILE
        _choice(f"{config_path}: instruction", str(meta.get("instruction", "text")), INSTRUCTION_MODES)
        retriever = None
        if generator.config.retrieval:
            _choice(f"{config_path}: query", str(meta.get("query", "both")), QUERY_MODES)
            retriever = _open_retriever(folder, meta, bank, encoder)
        return cls(
            generator,
            normalizer,
            EmbodimentSpec.from_dict(meta["embodiment"]),
            list(meta["cameras"]),
            encoder,
            retriever,
            meta=meta,
            n_action_steps=kwargs.pop("n_action_steps", meta.get("n_action_steps")),
            **kwargs,
        )


def bank_identity(bank: Any) -> dict:
    """What identifies a bank: its root, encoder identity, fragment parameters and counts."""
    m = bank.manifest
    return {
        "root": str(Path(bank.root).resolve()),
        "encoder": m.get("encoder"),
        "fragment_length": m.get("fragment_length"),
        "stride": m.get("stride"),
        "counts": m.get("counts"),
        "schema_version": m.get("schema_version"),
    }


def _open_retriever(folder: str | Path, meta: Mapping, bank: Any, encoder: Any) -> Any:
    from raea.bank import MemoryBank, Retriever, RetrieverConfig

    if bank is None:
        bank = meta.get("bank_path")
        if not bank:
            raise ValueError(
                f"{folder}: the policy retrieves (k={meta['generator']['k']}) but has no bank_path"
            )
    if isinstance(bank, str | Path):
        if not Path(bank).exists():
            raise FileNotFoundError(f"{folder}: memory bank {str(bank)!r} does not exist; pass bank=...")
        bank = MemoryBank.open(bank)
    if bank.fragment_length != meta["generator"]["fragment_length"]:
        raise ValueError(
            f"bank fragment_length {bank.fragment_length} != the generator's {meta['generator']['fragment_length']}"
        )
    rcfg = dict(meta.get("retriever") or {})
    rcfg["k"] = int(meta["generator"]["k"])
    return Retriever(bank, encoder, RetrieverConfig(**rcfg))


def _resize(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if image.shape[:2] == hw:
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((hw[1], hw[0]), Image.Resampling.BILINEAR), np.uint8)
