"""A replay buffer of tensors (one per field, a ring over the first dimension).

Fields are fixed by the first :meth:`ReplayBuffer.add`; storage is allocated once at the full
capacity, in the dtype and device of the added tensors. :meth:`state_dict` holds only the
filled part, so checkpoints grow with the data, not with the capacity.
"""

from __future__ import annotations

import torch


class ReplayBuffer:
    """Args: capacity: transitions kept (the oldest are overwritten)."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("replay capacity must be >= 1")
        self.capacity = capacity
        self.data: dict[str, torch.Tensor] = {}
        self.ptr = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, batch: dict[str, torch.Tensor]) -> None:
        """Append ``{field: [n, ...]}`` (every field the same ``n``; the fields of the first add)."""
        n = {v.shape[0] for v in batch.values()}
        if len(n) != 1:
            raise ValueError(f"replay add: fields have different lengths {sorted(n)}")
        n = n.pop()
        if not self.data:
            self.data = {k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=v.device)
                         for k, v in batch.items()}
        elif batch.keys() != self.data.keys():
            raise ValueError(f"replay add: fields {sorted(batch)} differ from {sorted(self.data)}")
        if n == 0:
            return
        if n > self.capacity:  # only the newest fit
            batch = {k: v[-self.capacity:] for k, v in batch.items()}
            n = self.capacity
        idx = (self.ptr + torch.arange(n)) % self.capacity
        for k, v in batch.items():
            self.data[k][idx.to(self.data[k].device)] = v.to(self.data[k].dtype)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self.size, (batch_size,), generator=generator)
        return {k: v[idx.to(v.device)] for k, v in self.data.items()}

    def state_dict(self) -> dict:
        return {"capacity": self.capacity, "ptr": self.ptr, "size": self.size,
                "data": {k: v[: self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"replay buffer saved with capacity {state['capacity']}, this run has {self.capacity}")
        self.ptr, self.size = state["ptr"], state["size"]
        self.data = {}
        for k, v in state["data"].items():
            full = torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=v.device)
            full[: v.shape[0]] = v
            self.data[k] = full
