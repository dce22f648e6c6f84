"""The experiment and model configs (YAML), installed with the package as ``cst_torchrl.configs``."""
