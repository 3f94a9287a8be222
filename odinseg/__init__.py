"""odinseg: ODIN (Omni-Dimensional INstance segmentation) in pure PyTorch.

Importing the package is cheap: torch and the model code load on first use
(``odinseg.load_model`` resolves lazily to :func:`odinseg.inference.api.load_model`).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "load_model"]


def __getattr__(name: str):
    if name == "load_model":
        from odinseg.inference.api import load_model

        return load_model
    raise AttributeError(f"module 'odinseg' has no attribute {name!r}")
