"""The simulator-state encoder: a fixed random Fourier feature map of the environment state vector.

REGENT (Sridhar et al., 2025) retrieves Meta-World demonstrations by the L2 distance between 39-d
simulator states and feeds the states to its policy. :class:`StateEncoder` gives raea the same input
(the ``"state"`` view, :data:`raea.schema.STATE_VIEW`) behind the frozen-encoder interface, so the bank,
the retriever and the generator use it as they use a camera's pooled image vector.

Inner product must rank like L2 distance, because the bank searches by maximum inner product over
unit vectors. Random Fourier features (Rahimi & Recht, 2007) do that: with ``w ~ N(0, I / l^2)`` and
``b ~ U(0, 2 pi)``, ``sqrt(2 / m) cos(w . x + b)`` has inner products that approximate the Gaussian
kernel ``exp(-|x - y|^2 / (2 l^2))``, which falls monotonically with the distance, and norms close to 1.
The map concatenates one block per length scale. The result approximates the mean of the blocks'
kernels and is L2-normalised, so distances at every scale count: the short one resolves a demo's nearest
frames (a median of 0.02-0.04 between demos of one Meta-World task), the long one whole phases of a
task (0.2-0.4 between random frames of a task). Beyond about twice the longest scale the similarity is
near 0 and no longer ranks. With a memory of one other demo of a Meta-World training task, the frame
this map ranks first is within 10% of the nearest frame's L2 distance in 90% of queries, and within 5%
with five demos (``benchmarks/bench_state_retrieval.py``, BENCHMARKS.md).
The map is seeded and never trained, like the fusion's projections.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.encoders.base import EncoderError, l2_normalize

STATE_FEATURES = 512
"""Output size: at most the fusion's 512, so its projection of the state space is an exact isometry."""
STATE_LENGTH_SCALES: tuple[float, ...] = (0.05, 0.2)
"""Kernel length scales, in the state's own units (metres for Meta-World's positions)."""
MAX_STATE_DIM = 4096
"""The largest state vector accepted (a bound on what a run config or dataset may ask for)."""
_VERSION = "random-fourier-features/v1"


class StateEncoder:
    """A frozen random Fourier feature map of ``(B, state_dim)`` state vectors to ``(B, dim)`` unit rows.

    Args:
        state_dim: size of the state vector (39 for Meta-World).
        dim: output size; split evenly between the length scales.
        length_scales: one block of features per scale.
        seed: seeds the random frequencies and phases.

    Attributes:
        modality: ``"state"``.
        identity: ``"state:random-fourier-features/v1:<state_dim>:<dim>:<scales>:<seed>"``.
    """

    modality = "state"

    def __init__(
        self,
        state_dim: int,
        dim: int = STATE_FEATURES,
        length_scales: Sequence[float] = STATE_LENGTH_SCALES,
        seed: int = 0,
    ) -> None:
        if not isinstance(state_dim, int | np.integer) or not 1 <= int(state_dim) <= MAX_STATE_DIM:
            raise EncoderError(f"state_dim must be an integer in 1..{MAX_STATE_DIM}, got {state_dim!r}")
        scales = tuple(float(s) for s in length_scales)
        if not scales or any(not np.isfinite(s) or s <= 0 for s in scales):
            raise EncoderError(f"length_scales must be positive numbers, got {list(length_scales)}")
        if not isinstance(dim, int | np.integer) or int(dim) < len(scales) or int(dim) % len(scales):
            raise EncoderError(
                f"dim must be a positive multiple of the {len(scales)} length scales, got {dim!r}"
            )
        self.state_dim, self.dim, self.length_scales, self.seed = int(state_dim), int(dim), scales, int(seed)
        rng = np.random.default_rng([self.seed, self.state_dim, self.dim])
        per = self.dim // len(scales)
        self._w = np.concatenate(
            [rng.standard_normal((self.state_dim, per)) / s for s in scales], axis=1
        ).astype(np.float64)
        self._b = rng.uniform(0.0, 2 * np.pi, self.dim)
        self.identity = (
            f"state:{_VERSION}:{self.state_dim}:{self.dim}:{','.join(repr(s) for s in scales)}:{self.seed}"
        )

    @classmethod
    def from_identity(cls, identity: str) -> StateEncoder:
        """The encoder an :attr:`identity` string names.

        Raises:
            EncoderError: the string is not a state encoder identity of this version.
        """
        parts = str(identity).split(":")
        try:
            if len(parts) != 6 or parts[:2] != ["state", _VERSION]:
                raise ValueError("not a state encoder identity of this version")
            scales = [float(s) for s in parts[4].split(",")]
            return cls(int(parts[2]), int(parts[3]), scales, int(parts[5]))
        except ValueError as e:
            raise EncoderError(f"unknown state encoder identity {identity!r}: {e}") from e

    def _check(self, states: Any) -> np.ndarray:
        x = np.asarray(states)
        if x.dtype.kind not in "fiu" or x.ndim != 2 or x.shape[1] != self.state_dim:
            raise EncoderError(
                f"state vectors must be a numeric (B, {self.state_dim}) array, got {x.dtype} {x.shape}"
            )
        x = x.astype(np.float64)
        if not np.isfinite(x).all():
            raise EncoderError("state vectors hold NaN or infinite values")
        return x

    def encode(self, states: Any) -> np.ndarray:
        """``(B, state_dim)`` -> ``(B, dim)`` float32 unit rows."""
        x = self._check(states)
        return l2_normalize(np.cos(x @ self._w + self._b))

    def encode_tokens(self, states: Any) -> tuple[np.ndarray, np.ndarray]:
        """The image encoder's interface: the vectors ``(B, dim)`` and one token per state ``(B, 1, dim)``."""
        pooled = self.encode(states)
        return pooled, pooled[:, None, :]
