"""The RAEA policy generator and agent (paper §3.3).

- :class:`RAEAConfig` (configuration_raea): sizes and switches, validated.
- :class:`RAEAGenerator` (modeling_raea): main branch, retrieved-policy processor, cross-attention fusion
  (Eq. 1-4), action head; ``forward(batch) -> (loss, info)``, ``predict(batch) -> (B, H, 9)``.
- :class:`Normalizer` (normalize): per-embodiment action/proprio statistics.
- :class:`RAEAPolicy` (policy): encoders + retriever + generator; ``select_action(observation)``.
"""

from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.normalize import Normalizer, Stats, compute_normalizer
from raea.policy.persistence import load_generator, save_generator
from raea.policy.policy import RAEAPolicy

__all__ = [
    "Normalizer",
    "RAEAConfig",
    "RAEAGenerator",
    "RAEAPolicy",
    "Stats",
    "compute_normalizer",
    "load_generator",
    "save_generator",
]
