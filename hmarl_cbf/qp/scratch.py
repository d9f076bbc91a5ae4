"""Reusable scratch memory for the solver's large temporaries.

On CPU every fresh tensor of more than a few hundred kilobytes comes from glibc's ``mmap`` or
from a heap top that ``free`` trims again, so it page-faults on first touch: for the
two-variable dual screen's ``[pairs, B]`` tensors that cost more than the arithmetic
(measured: the screen at ``B = 1024, M = 12`` took 2.3–2.6 ms with fresh tensors and
0.9 ms with reused ones). Writing those temporaries into one buffer kept per thread, dtype
and device avoids it. GPU tensors gain nothing but lose nothing either.
"""

from __future__ import annotations

import threading

import torch

#: Largest buffer kept between calls (elements); bigger requests get a fresh tensor.
MAX_KEPT_ELEMENTS = 1 << 23

_local = threading.local()


def scratch(numel: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A flat tensor of ``numel`` uninitialised elements, valid until the next call on this
    thread with the same dtype and device (callers must not let it, or views of it, escape)."""
    if numel > MAX_KEPT_ELEMENTS:
        return torch.empty(numel, dtype=dtype, device=device)
    buffers = getattr(_local, "buffers", None)
    if buffers is None:
        buffers = _local.buffers = {}
    key = (dtype, device)
    buf = buffers.get(key)
    if buf is None or buf.numel() < numel:
        buf = buffers[key] = torch.empty(max(numel, 1 << 16), dtype=dtype, device=device)
    return buf[:numel]
