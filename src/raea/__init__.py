"""raea: Retrieval-Augmented Embodied Agents (Zhu et al., CVPR 2024)."""

__version__ = "0.1.0"
