"""Several :class:`~.worker.SlotWorker` envs stepped in parallel, one process each.

MetaDrive runs one engine per process and is single-threaded, so parallel environments need
one process each. :class:`WorkerPool` starts them (``spawn`` context: a fresh interpreter,
no state inherited from the trainer) and broadcasts calls; each worker answers over its own
pipe, and an exception inside a worker is re-raised here with the worker's traceback.
``processes=False`` keeps a single worker in this process (debugging, tests).
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from typing import Any


class WorkerError(RuntimeError):
    """A MetaDrive worker raised; the message holds its traceback."""


def _serve(conn, kwargs: dict[str, Any]) -> None:
    from .worker import SlotWorker

    try:
        worker = SlotWorker(**kwargs)
        conn.send(("ok", None))
    except Exception:  # noqa: BLE001 - reported to the parent
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            method, args = conn.recv()
        except (EOFError, OSError):  # the parent went away without closing us
            worker.close()
            return
        if method == "close":
            worker.close()
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", getattr(worker, method)(*args)))
        except Exception:  # noqa: BLE001
            conn.send(("error", traceback.format_exc()))


class WorkerPool:
    """``len(worker_kwargs)`` workers; :meth:`call` runs a method on every (or some) of them."""

    def __init__(self, worker_kwargs: list[dict[str, Any]], processes: bool = True):
        self.processes = processes
        if not processes:
            if len(worker_kwargs) != 1:
                raise ValueError("MetaDrive runs one engine per process: processes=False needs num_envs=1")
            from .worker import SlotWorker

            self._local = [SlotWorker(**worker_kwargs[0])]
            return
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for kw in worker_kwargs:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(child, kw), daemon=True)
            proc.start()
            self._conns.append(parent)
            self._procs.append(proc)
        for conn in self._conns:
            self._answer(conn)

    def __len__(self) -> int:
        return len(self._local) if not self.processes else len(self._conns)

    @staticmethod
    def _answer(conn):
        try:
            status, value = conn.recv()
        except EOFError as err:
            raise WorkerError("a MetaDrive worker process died (see its output above)") from err
        if status == "error":
            raise WorkerError(f"a MetaDrive worker failed:\n{value}")
        return value

    def call(self, method: str, args: list[tuple] | None = None, which: list[int] | None = None) -> list[Any]:
        """Call ``method(*args[k])`` on workers ``which`` (default all), in parallel; returns
        their results in order."""
        which = list(range(len(self))) if which is None else list(which)
        args = args if args is not None else [()] * len(which)
        if not self.processes:
            return [getattr(self._local[i], method)(*a) for i, a in zip(which, args, strict=True)]
        for i, a in zip(which, args, strict=True):
            self._conns[i].send((method, a))
        return [self._answer(self._conns[i]) for i in which]

    def close(self) -> None:
        if not self.processes:
            for w in self._local:
                w.close()
            self._local = []
            return
        for conn, proc in zip(self._conns, self._procs, strict=True):
            try:
                conn.send(("close", ()))
                conn.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
