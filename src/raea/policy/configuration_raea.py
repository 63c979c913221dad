"""Configuration of the RAEA policy generator (paper §3.3).

One frozen dataclass, :class:`RAEAConfig`, holds every size and switch of the generator in
:mod:`raea.policy.modeling_raea`: the main branch, the retrieved-policy processor, the cross-attention
fusion (Eq. 1-4), the action head, and the baseline / ablation switches of paper Tables 2-3.
Values are checked in ``__post_init__``; a bad value raises :class:`~raea.errors.UserError` naming it.

The default size (d_model 64, one layer per stage) keeps a 2000-step run on a 2-core CPU near 10 minutes
(BENCHMARKS.md, "Training").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from raea.errors import UserError, suggest
from raea.schema import MAX_DIM

CrossAttention = Literal["literal", "standard"]
Status = Literal["all", "no_proprio", "no_action_proprio"]
FragmentTokens = Literal["all", "status", "relative"]

CROSS_ATTENTION_CHOICES: tuple[str, ...] = ("literal", "standard")
STATUS_CHOICES: tuple[str, ...] = ("all", "no_proprio", "no_action_proprio")
FRAGMENT_TOKENS_CHOICES: tuple[str, ...] = ("all", "status", "relative")
OBSERVATION_MODALITIES: tuple[str, ...] = ("image", "pointcloud", "video")
NO_OBSERVATION = "none"
"""``--observation none``: the main branch sees no image (retrieval still queries with the cameras)."""
DEFAULT_VIDEO_FRAMES = 4


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raises :class:`~raea.errors.UserError` naming ``name`` and ``value`` unless ``value`` is a choice."""
    if value not in choices:
        raise UserError(f"{name} must be one of {list(choices)}, got {value!r}.{suggest(value, choices)}")


def _positive(name: str, value: int) -> None:
    if not isinstance(value, int) or value < 1:
        raise UserError(f"{name} must be an integer >= 1, got {value!r}")


def parse_observation(spec: str) -> tuple[str, ...]:
    """``"image+pointcloud"`` -> ``("image", "pointcloud")``: the main-branch observation of paper Table 2;
    ``"none"`` -> ``()``: no image in the main branch (a generalist that must read its memory).

    Raises:
        ValueError: an unknown modality (with a suggestion), a repeated one, or no ``image``.
    """
    if str(spec).strip() == NO_OBSERVATION:
        return ()
    parts = tuple(p.strip() for p in str(spec).split("+"))
    for p in parts:
        check_choice("observation modality", p, OBSERVATION_MODALITIES)
    if len(set(parts)) != len(parts):
        raise UserError(f"observation {spec!r} names a modality twice")
    if "image" not in parts:
        raise UserError(
            f"observation {spec!r} has no 'image': point cloud and video are added to the current camera "
            f"images, as in paper Table 2 ({NO_OBSERVATION!r} alone leaves the main branch without images)"
        )
    return parts


@dataclass(frozen=True)
class RAEAConfig:
    """Sizes and switches of the policy generator.

    Attributes:
        d_model: width of every token.
        n_heads: attention heads (main branch, processor and fusion).
        main_layers: Transformer layers of the main branch before fusion.
        retrieved_layers: Transformer layers of the retrieved-policy processor.
        post_layers: Transformer layers of the main branch after fusion.
        k: retrieved fragments per sample; ``0`` = retrieval off, the plain behaviour-cloning network.
        fragment_length: L, steps per retrieved fragment (must equal the bank's fragment length).
        chunk: H, future actions predicted per call (1 = the paper's single action).
        n_cameras: V, camera views of the main observation.
        image_tokens: N, image-encoder spatial tokens per camera (h*w of the feature map).
        obs_dim: image-encoder channel / pooled size (1280 for EfficientNet-Lite0).
        instr_dim: text-encoder vector size (384 for all-MiniLM-L6-v2).
        n_readouts: learnable readout tokens that feed the action head.
        cross_attention: ``"standard"`` = Q from the main branch, K/V from the retrieved tokens;
            ``"literal"`` = Q from the retrieved tokens, K/V from the main input, as Eq. 1-2 are written
            (the result flows back into the main branch through a second attention, see the modeling module).
        fusion_gate: scale the fusion's attention and MLP outputs by ``tanh(g)`` with learnable ``g``
            initialised to 0 (Flamingo's gated cross-attention), so training starts from the retrieval-off
            network and opens the gate only as far as retrieval lowers the loss. Not in the paper; off by
            default.
        sc_rates: r_i, the token down-sampling rate of SC(., r_i) for each head (len == n_heads).
        dropout: dropout in every Transformer layer.
        status: which status information of the retrieved fragments is used (paper Table 3):
            ``"all"``, ``"no_proprio"`` or ``"no_action_proprio"``.
        use_instruction: feed the current instruction token to the main branch (paper Table 2).
        use_observation: feed the current image tokens to the main branch (paper Table 2). Off, the
            images still make the retrieval query; the generator sees the scene only through its memory.
        use_proprio: feed the current proprio token to the main branch.
        use_pointcloud: feed the current point cloud to the main branch as ``pointcloud_views`` tokens, one
            per depth view of :class:`raea.encoders.PointCloudEncoder` (paper Table 2, "Image + Point Cloud").
        pointcloud_views: point-cloud tokens (the encoder's depth views; 3 = top, front, side).
        video_frames: past frames fed to the main branch as pooled image tokens per camera (paper Table 2,
            "Image + Video"); 0 = off. Frame j is the one ``j * video_stride`` steps back (clipped at the
            episode's first frame).
        video_stride: steps between those frames; the policy must predict every ``video_stride`` steps
            (``n_action_steps``), which is when it sees a frame.
        fragment_tokens: what a retrieved fragment shows besides its status information (not in the
            paper): ``"all"``, its instruction and observation vectors (the paper's); ``"status"``,
            neither, so no fragment names its task and a network trained across tasks must read the
            fragments' actions and proprio; ``"relative"``, no instruction and the fragment's observation
            vector minus the query's (what differs between now and the fragment's first frame, in units
            where a unit vector's entries are about 1).
        anchor_lambda: REGENT's interpolation inside the generator (0 = off): the predicted chunk becomes
            ``w * a_NN + (1 - w) * a_pred`` with ``a_NN`` the first retrieved fragment's actions (step h of
            the chunk from the fragment's step h) and ``w = exp(-anchor_lambda * d / anchor_scale)``,
            ``d = 1 - cos`` of the query's and the fragment's observation vectors. Training puts the loss
            on the mix, so the network learns to correct the nearest demonstration rather than to replace
            it. Needs ``k > 0`` and a bank of one embodiment (the fragment's normalised actions are mixed).
        anchor_scale: the distance scale of ``anchor_lambda`` (the training bank's,
            :func:`raea.policy.scope.distance_scale`).
    """

    d_model: int = 64
    n_heads: int = 4
    main_layers: int = 1
    retrieved_layers: int = 1
    post_layers: int = 1
    k: int = 4
    fragment_length: int = 8
    chunk: int = 4
    n_cameras: int = 2
    image_tokens: int = 16
    obs_dim: int = 1280
    instr_dim: int = 384
    n_readouts: int = 4
    cross_attention: CrossAttention = "standard"
    fusion_gate: bool = False
    sc_rates: tuple[int, ...] = (1, 2, 4, 8)
    dropout: float = 0.1
    status: Status = "all"
    use_instruction: bool = True
    use_observation: bool = True
    use_proprio: bool = True
    use_pointcloud: bool = False
    pointcloud_views: int = 3
    video_frames: int = 0
    video_stride: int = 4
    fragment_tokens: FragmentTokens = "all"
    anchor_lambda: float = 0.0
    anchor_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("d_model", "n_heads", "fragment_length", "chunk", "n_cameras", "image_tokens"):
            _positive(name, getattr(self, name))
        for name in ("obs_dim", "instr_dim", "n_readouts", "main_layers", "pointcloud_views", "video_stride"):
            _positive(name, getattr(self, name))
        for name in ("retrieved_layers", "post_layers", "k", "video_frames"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise UserError(f"{name} must be an integer >= 0, got {value!r}")
        if self.d_model % self.n_heads:
            raise UserError(
                f"d_model must be divisible by n_heads, got {self.d_model} for d_model and {self.n_heads} for n_heads"
            )
        object.__setattr__(self, "sc_rates", tuple(self.sc_rates))
        if len(self.sc_rates) != self.n_heads:
            raise UserError(
                f"sc_rates needs one down-sampling rate per head: got {len(self.sc_rates)} rates "
                f"{list(self.sc_rates)} for n_heads={self.n_heads}"
            )
        bad = [r for r in self.sc_rates if not isinstance(r, int) or r < 1]
        if bad:
            raise UserError(f"sc_rates must be integers >= 1, got {list(self.sc_rates)} (bad: {bad})")
        if not 0.0 <= self.dropout < 1.0:
            raise UserError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not 0.0 <= self.anchor_lambda <= 1000.0:  # NaN fails too
            raise UserError(f"anchor_lambda must be in 0..1000 (0 = off), got {self.anchor_lambda!r}")
        if not 0.0 < self.anchor_scale < float("inf"):
            raise UserError(f"anchor_scale must be a positive finite number, got {self.anchor_scale!r}")
        if self.anchor_lambda > 0 and self.k == 0:
            raise UserError(
                f"anchor_lambda={self.anchor_lambda} anchors the output to a retrieved fragment, but k=0 "
                "retrieves none"
            )
        check_choice("cross_attention", self.cross_attention, CROSS_ATTENTION_CHOICES)
        check_choice("status", self.status, STATUS_CHOICES)
        check_choice("fragment_tokens", self.fragment_tokens, FRAGMENT_TOKENS_CHOICES)
        if self.fragment_tokens == "status" and self.status == "no_action_proprio":
            raise UserError(
                "fragment_tokens='status' with status='no_action_proprio' leaves a retrieved fragment nothing "
                "to show (no instruction, observation, actions or proprio)"
            )
        if not (self.use_instruction or self.use_observation or self.use_proprio):
            raise UserError(
                "the main branch needs at least one input: use_instruction, use_observation and use_proprio "
                "are all False"
            )

    @property
    def observation(self) -> str:
        """The main branch's observation modalities as ``raea train --observation`` spells them."""
        parts = ["image"] if self.use_observation else []
        parts += ["pointcloud"] * self.use_pointcloud + ["video"] * (self.video_frames > 0)
        return "+".join(parts) or "none"

    @property
    def action_dim(self) -> int:
        """Padded action size (:data:`raea.schema.MAX_DIM`)."""
        return MAX_DIM

    @property
    def retrieval(self) -> bool:
        """Whether the network has the retrieved-policy processor and fusion (``k > 0``)."""
        return self.k > 0

    @property
    def anchored(self) -> bool:
        """Whether the output is interpolated with the nearest retrieved fragment's (``anchor_lambda``)."""
        return self.anchor_lambda > 0

    @property
    def needs_query_obs(self) -> bool:
        """Whether a batch carries the query's pooled observation vector (anchoring, relative fragments)."""
        return self.anchored or (self.retrieval and self.fragment_tokens == "relative")

    def tokens_per_fragment(self) -> int:
        """Tokens one retrieved fragment contributes, policy token included."""
        n = {"all": 2, "relative": 1, "status": 0}[self.fragment_tokens] + 1  # instr, obs; policy token
        if self.status in ("all", "no_proprio"):
            n += self.fragment_length  # action tokens
        if self.status == "all":
            n += 1 + self.fragment_length  # state token, proprio tokens
        return n

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["sc_rates"] = list(self.sc_rates)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RAEAConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            hints = "".join(suggest(u, names) for u in unknown)
            raise UserError(f"unknown RAEAConfig field(s) {unknown}.{hints}")
        kw = dict(d)
        if "sc_rates" in kw:
            kw["sc_rates"] = tuple(kw["sc_rates"])
        return cls(**kw)
