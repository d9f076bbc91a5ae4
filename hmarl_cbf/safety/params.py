"""The parameter vector ``φ`` of the safety QP and its squashing into ``(0, φ_max]``.

Layout (paper eq. ``QP_CBF``): ``H`` diagonal (``nu``), ``F`` (``nu``), then per barrier family
its class-K gains (one per relative-degree order) and shape parameters, then per CLF its rate
``φ_v`` and slack weight ``φ_e``. A policy outputs unconstrained values ``raw``; the layer uses
``φ = φ_min + (φ_max − φ_min) · sigmoid(raw)`` with ``φ_min = 1e-4 φ_max``, so every parameter
lies in ``[φ_min, φ_max] ⊂ (0, φ_max]`` whatever the network says (even for saturated outputs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class QPParameterSpec:
    """Names, slices and defaults of the entries of ``φ``.

    Attributes:
        phi_max: common upper bound of every parameter.
        entries: ordered ``(name, size, default)``; defaults in ``(0, φ_max]``.
    """

    phi_max: float
    entries: list[tuple[str, int, list[float]]] = field(default_factory=list)

    def add(self, name: str, default: list[float]) -> None:
        if any(e[0] == name for e in self.entries):
            raise ValueError(f"duplicate QP parameter {name!r}")
        for v in default:
            if not 0.0 < v <= self.phi_max:
                raise ValueError(f"default {v} of {name!r} is outside (0, phi_max={self.phi_max}]")
        self.entries.append((name, len(default), list(default)))

    @property
    def dim(self) -> int:
        """Length of ``φ``."""
        return sum(size for _, size, _ in self.entries)

    def size(self, name: str) -> int:
        """Length of entry ``name``."""
        return next(size for n, size, _ in self.entries if n == name)

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size, _ in self.entries:
            out[name] = slice(start, start + size)
            start += size
        return out

    def split(self, phi: torch.Tensor) -> dict[str, torch.Tensor]:
        """``φ [..., dim]`` -> ``{name: [..., size]}``."""
        if phi.shape[-1] != self.dim:
            raise ValueError(f"QP parameters have size {phi.shape[-1]}, expected {self.dim}")
        return {name: phi[..., s] for name, s in self.slices().items()}

    def default(self, dtype=torch.float32) -> torch.Tensor:
        """Default ``φ [dim]``."""
        return torch.tensor([v for _, _, d in self.entries for v in d], dtype=dtype)

    @property
    def phi_min(self) -> float:
        """Smallest value :meth:`squash` returns (strictly positive)."""
        return 1e-4 * self.phi_max

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        """Unconstrained ``raw [..., dim]`` -> ``φ ∈ [φ_min, φ_max]``."""
        return self.phi_min + (self.phi_max - self.phi_min) * torch.sigmoid(raw)

    def unsquash(self, phi: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`squash` (e.g. to initialise a policy at the defaults)."""
        p = ((phi - self.phi_min) / (self.phi_max - self.phi_min)).clamp(1e-6, 1 - 1e-6)  # finite in float32
        return torch.log(p) - torch.log1p(-p)
