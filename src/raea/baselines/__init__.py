"""Baselines trained on the same demonstrations as RAEA (paper §4).

- :mod:`raea.baselines.mlp`: pretrained-feature MLP policy (R3M-style), ``train_mlp``.
- :mod:`raea.baselines.vinn`: nearest-neighbour action retrieval (VINN-style), ``build_vinn``.
- :mod:`raea.baselines.features`: frozen ImageNet features of demo frames, cached once.

Import the submodules directly (they load torch / onnxruntime).
"""
