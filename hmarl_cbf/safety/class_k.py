"""Extended class-K functions ``α(b; φ)`` with learnable positive gains ``φ ∈ (0, φ_max]``.

All are odd, strictly increasing and zero at zero, so they are valid for ``b < 0`` too
(extended class K), which keeps a CBF condition meaningful after a violation.
Shapes: ``b [...]`` and ``gain [...]`` broadcast; output like ``b``.
"""

from __future__ import annotations

from typing import Literal

import torch

ClassKName = Literal["linear", "cubic", "tanh"]


def linear(b: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """``α(b) = φ·b``."""
    return gain * b


def cubic(b: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """``α(b) = φ·b³`` (gentle near the boundary, strong far from it)."""
    return gain * b**3


def tanh(b: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """``α(b) = φ·tanh(b)`` (bounded decay rate)."""
    return gain * torch.tanh(b)


CLASS_K = {"linear": linear, "cubic": cubic, "tanh": tanh}


def get_class_k(name: ClassKName):
    """Class-K function by name; raises ``ValueError`` listing the valid names."""
    try:
        return CLASS_K[name]
    except KeyError:
        raise ValueError(f"unknown class-K function {name!r}; choose one of {sorted(CLASS_K)}") from None
