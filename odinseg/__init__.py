"""odinseg: ODIN (Omni-Dimensional INstance segmentation) in pure PyTorch.

Importing the package is cheap: torch and the model code load on first use.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
