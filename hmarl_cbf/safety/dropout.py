"""The paper's "random constraint dropout" ablation: each agent loses a set of barrier families
(the road boundary) with probability ``p``, independently per agent and step."""

from __future__ import annotations

import dataclasses

import torch

from .layer import SafetyInputs


def drop_constraints(inputs: SafetyInputs, families: tuple[str, ...], p: float,
                     generator: torch.Generator | None = None) -> SafetyInputs:
    """``inputs`` with every row of ``families`` masked for a Bernoulli(``p``) draw of the agents
    (``[B, N]``, one draw per agent); ``inputs`` itself is unchanged. Families absent from
    ``inputs.masks`` (e.g. no obstacles in this env) are skipped; ``p = 0`` returns ``inputs``."""
    if p <= 0.0:
        return inputs
    lead = inputs.x.shape[:-1]
    keep = torch.rand(lead, generator=generator, device=inputs.x.device) >= p
    masks = dict(inputs.masks)
    for name in families:
        if name in masks:
            m = masks[name]
            masks[name] = m & keep.reshape(lead + (1,) * (m.dim() - len(lead)))
    return dataclasses.replace(inputs, masks=masks)
