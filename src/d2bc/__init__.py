"""d2bc: offline behaviour cloning with diffusion models (MSE-BC, Diffusion-BC, Diffusion-2BC)."""

__version__ = "0.1.0"
