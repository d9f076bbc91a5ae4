"""Float 0/1 masks for the solver's hot loops.

On CPU, torch's bool kernels are several times slower than float arithmetic on tensors of
10⁴–10⁶ elements (measured with torch 2.13 on this project's VM, 67k elements, one thread:
``a > b`` into bool 41 µs, ``torch.where`` 260 µs; a comparison written into a float tensor
8 µs, a multiply 8 µs). The two-variable dual screen (:mod:`.planar`) therefore keeps its masks
as float ``0/1`` tensors: ``and`` is a product, and excluding a candidate adds a large negative
cost.
"""

from __future__ import annotations

import torch


def gt(a: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
    """``1.0`` where ``a > b`` else ``0.0`` (dtype and broadcast shape of ``a``, ``b``)."""
    shape = torch.broadcast_shapes(a.shape, b.shape) if isinstance(b, torch.Tensor) else a.shape
    return torch.gt(a, b, out=a.new_empty(shape))


def ge(a: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
    """``1.0`` where ``a ≥ b`` else ``0.0``."""
    shape = torch.broadcast_shapes(a.shape, b.shape) if isinstance(b, torch.Tensor) else a.shape
    return torch.ge(a, b, out=a.new_empty(shape))
