"""MetaDrive workers as Ray actors (env argument ``backend=ray``).

One actor per env, each its own process holding one MetaDrive engine (the driver holds none),
behind the interface of :class:`~.pool.WorkerPool` — :meth:`RayWorkerPool.call`,
:meth:`RayWorkerPool.arrays`, :meth:`RayWorkerPool.close` — so the env does not know which
backend steps it. The actors can live on other machines of a Ray cluster (``ray_address``,
``auto`` for the cluster this machine belongs to); without an address a local Ray is started on
demand with this machine's cores, or the one already running in this process is used.

**The same numbers as the local pool.** The numpy arrays of the shared methods' dict results
leave the dicts and are returned stacked by :meth:`RayWorkerPool.arrays`, floats stored as
``shared_float_dtype``, exactly as the local pool's shared block stores them: an env steps to
the same features, rewards and respawns on either backend.

Ray is an optional extra (``pip install -e '.[ray]'``); without it ``backend=ray`` fails with
one line that says so.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..base import EnvArgumentError
from .pool import WorkerDied, WorkerError

RAY_WORKER_DIED = "a MetaDrive worker (a Ray actor) died: its process ended or its node was lost"
RAY_MISSING = "backend=ray needs Ray, which is not installed: pip install -e '.[ray]' (ray[tune]==2.60.0)"


class RayMissingError(EnvArgumentError):
    """``backend=ray`` without Ray installed (one line: how to install it)."""


def require_ray():
    """The ``ray`` module, or :class:`RayMissingError`."""
    try:
        import ray
    except ImportError as err:
        raise RayMissingError(RAY_MISSING) from err
    return ray


#: The environment variable ``--ray-address`` sets: the default ``ray_address`` of every env.
RAY_ADDRESS_VARIABLE = "HMARL_RAY_ADDRESS"


def init_ray(address: str = "", num_cpus: int | None = None):
    """Connect to Ray (``address``, else :data:`RAY_ADDRESS_VARIABLE`: a cluster's, ``auto``;
    neither: the Ray already running in this process, else a local one with ``num_cpus`` CPUs,
    default this machine's cores) and return the module."""
    ray = require_ray()
    address = address or os.environ.get(RAY_ADDRESS_VARIABLE, "")
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:  # its workers at normal priority (Ray's default niceness 15 starves them beside other work)
            ray.init(num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False,
                     _system_config={"worker_niceness": 0})
    return ray


class _Worker:
    """The actor: one :class:`~.worker.SlotWorker` (one MetaDrive engine) in its own process."""

    def __init__(self, kwargs: dict[str, Any]):
        from .worker import SlotWorker

        self.worker = SlotWorker(**kwargs)

    def ready(self) -> bool:
        return True

    def call(self, method: str, args: tuple):
        return getattr(self.worker, method)(*args)

    def close(self) -> None:
        self.worker.close()


class RayWorkerPool:
    """``len(worker_kwargs)`` MetaDrive workers as Ray actors (one CPU each).

    Args:
        worker_kwargs: one :class:`~.worker.SlotWorker` keyword dict per env.
        shared: methods whose dict results' numpy arrays are read with :meth:`arrays`;
            ``shared_float_dtype``: how their floats are stored (as the local pool's block).
        address: the Ray cluster to join (see :func:`init_ray`).
    """

    def __init__(self, worker_kwargs: list[dict[str, Any]], shared: tuple[str, ...] = (),
                 shared_float_dtype: str = "<f4", address: str = ""):
        self._ray = init_ray(address)
        self._actor = self._ray.remote(num_cpus=1)(_Worker)
        self.shared_methods, self.shared_float_dtype = tuple(shared), shared_float_dtype
        self._kwargs = list(worker_kwargs)
        self._actors = [self._actor.remote(kw) for kw in worker_kwargs]
        self._rows: list[dict[str, np.ndarray] | None] = [None] * len(worker_kwargs)
        self._gather([a.ready.remote() for a in self._actors])  # every engine started (or its error)

    def restart(self, i: int) -> None:
        """Replace actor ``i`` by a new one (the same arguments); the caller resets it."""
        try:
            self._ray.kill(self._actors[i])
        except self._ray.exceptions.RayError:
            pass
        self._actors[i] = self._actor.remote(self._kwargs[i])
        self._gather([self._actors[i].ready.remote()])

    def __len__(self) -> int:
        return len(self._actors)

    def _gather(self, refs: list) -> list[Any]:
        """Every result, in order; a worker that raised or died is re-raised as
        :class:`~.pool.WorkerError` after every answer has been read."""
        exc = self._ray.exceptions
        results, error, dead = [], None, []
        for k, ref in enumerate(refs):
            try:
                results.append(self._ray.get(ref))
            except exc.RayActorError:
                dead.append(k)
                results.append(None)
            except exc.RayTaskError as err:
                error = error or WorkerError(f"a MetaDrive worker failed:\n{err}")
                results.append(None)
        if error is not None:
            raise error
        if dead:
            raise WorkerDied(RAY_WORKER_DIED, dead, results)
        return results

    def call(self, method: str, args: list[tuple] | None = None, which: list[int] | None = None) -> list[Any]:
        """Call ``method(*args[k])`` on workers ``which`` (default all), in parallel; returns
        their results in order (the shared methods' numpy arrays taken out, see :meth:`arrays`)."""
        which = list(range(len(self))) if which is None else list(which)
        args = args if args is not None else [()] * len(which)
        died = None
        try:
            results = self._gather([self._actors[i].call.remote(method, a) for i, a in zip(which, args, strict=True)])
        except WorkerDied as err:  # positions in ``which`` -> worker indices; the living answered
            died, results = WorkerDied(str(err), [which[k] for k in err.which], err.results), err.results
        if method in self.shared_methods:
            for i, result in zip(which, results, strict=True):
                if result is not None:
                    self._rows[i] = {k: np.asarray(result.pop(k), self.shared_float_dtype if v.dtype.kind == "f"
                                                   else v.dtype) for k, v in list(result.items())
                                     if isinstance(v, np.ndarray)}
        if died is not None:
            raise died
        return results

    def arrays(self) -> dict[str, np.ndarray]:
        """``[n_workers, ...]`` per array of the last shared call of every worker (a copy)."""
        if any(row is None for row in self._rows):
            raise RuntimeError("no shared method has been called yet on every worker")
        return {k: np.stack([row[k] for row in self._rows]) for k in self._rows[0]}

    def close(self) -> None:
        """Close every engine and end the actors (a dead actor is skipped)."""
        for actor in self._actors:
            try:
                self._ray.get(actor.close.remote())
            except self._ray.exceptions.RayError:
                pass
            self._ray.kill(actor)
        self._actors, self._rows = [], []
