"""Experiments: the paper's pipelines, configured with Hydra (``configs/``). The top layer: the only
part of ``cst_torchrl`` that imports the domains in ``envs``."""
