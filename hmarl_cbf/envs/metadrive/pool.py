"""Several :class:`~.worker.SlotWorker` envs stepped in parallel, one process each.

MetaDrive runs one engine per process and is single-threaded, so parallel environments need
one process each. :class:`WorkerPool` starts them (``spawn`` context: a fresh interpreter,
no state inherited from the trainer) and broadcasts calls; each worker answers over its own
pipe, and an exception inside a worker is re-raised here with the worker's traceback.
``processes=False`` keeps a single worker in this process (debugging, tests).

**Shared arrays.** The per-step features are a few dozen numpy arrays; pickling them through
the pipe cost about a millisecond per step. With ``shared=(method, ...)``, the numpy arrays in
those methods' dict results travel through one shared-memory block instead (a fixed layout,
learnt from the first such result): each worker writes its row, only the small rest of the
dict goes through the pipe, and :meth:`WorkerPool.arrays` returns every worker's arrays
stacked, copied out of the block in one go.

**Spin wait.** While the workers step, this process waits. A process asleep in ``recv``
wakes up slowly on a virtual machine and then runs on cold caches (measured: 0.2 ms of
latency and a 20 % slower safety layer per step); when a core is left over for this
process (fewer workers than cores), it polls its pipes for up to :data:`SPIN_S` instead.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import select
import time
import traceback
from multiprocessing import shared_memory
from typing import Any

import numpy as np


class SharedArrays:
    """Named arrays ``[n_rows, *shape]`` packed in one buffer (shared memory, or a plain
    buffer when ``name`` is ``None`` and ``create`` is false: the in-process worker).

    ``layout``: key -> ``(shape, dtype str)`` of one row. Row ``k`` of every key belongs to
    worker ``k``; :meth:`write` fills one row, :meth:`snapshot` copies the whole buffer once
    and returns views of the copy."""

    def __init__(self, layout: dict[str, tuple[tuple[int, ...], str]], n_rows: int, name: str | None = None,
                 create: bool = True):
        self.layout, self.n_rows = layout, n_rows
        self.offsets, size = {}, 0
        for key, (shape, dtype) in layout.items():
            self.offsets[key] = size
            size += -(-n_rows * int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize // 8) * 8
        self.size = max(size, 8)
        # (key, [n_rows, *shape], dtype, offset): one array constructor per view
        self._specs = [(k, (n_rows, *shape), np.dtype(dtype), self.offsets[k]) for k, (shape, dtype) in layout.items()]
        self.shm, self._owner = None, create
        if create:
            self.shm = shared_memory.SharedMemory(create=True, size=self.size)
            buf = self.shm.buf
        elif name is not None:
            self.shm = shared_memory.SharedMemory(name=name)
            buf = self.shm.buf
        else:
            buf = memoryview(bytearray(self.size))
        self._raw = np.frombuffer(buf, np.uint8, self.size)
        self.views = self._views(self._raw)

    @property
    def name(self) -> str | None:
        return self.shm.name if self.shm is not None else None

    def _views(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        return {k: np.ndarray(shape, dtype, buffer=raw, offset=off) for k, shape, dtype, off in self._specs}

    def write(self, row: int, arrays: dict[str, Any]) -> None:
        """Copy ``arrays[key]`` (cast to the layout's dtype) into row ``row``, and remove those
        keys from ``arrays``; a shape that does not match the layout is an error."""
        for key, view in self.views.items():
            if key not in arrays:
                raise ValueError(f"shared array {key!r} is missing from the result (keys: {sorted(arrays)}); "
                                 "every call of a shared method must return the same arrays")
            value = arrays.pop(key)
            if np.shape(value) != view.shape[1:]:
                raise ValueError(f"shared array {key!r} has shape {np.shape(value)}, the layout says "
                                 f"{view.shape[1:]}")
            view[row] = value

    def snapshot(self) -> dict[str, np.ndarray]:
        """Every key's ``[n_rows, *shape]`` array, from one copy of the buffer."""
        return self._views(self._raw.copy())

    def close(self) -> None:
        """Release the buffer (the creating process also removes the shared block)."""
        self.views, self._raw = {}, None  # first: no view of the mapping may outlive it
        if self.shm is not None:
            self.shm.close()
            if self._owner:
                self.shm.unlink()
            self.shm = None

    def __del__(self):  # an env garbage-collected without close()
        self.close()


def array_layout(result: dict[str, Any], float_dtype: str) -> dict[str, tuple[tuple[int, ...], str]]:
    """The layout of the numpy arrays of ``result`` (floating arrays stored as ``float_dtype``)."""
    return {k: (v.shape, float_dtype if v.dtype.kind == "f" else v.dtype.str)
            for k, v in result.items() if isinstance(v, np.ndarray)}


#: Longest busy-wait for a worker's answer before blocking [s] (resets and slow calls block).
SPIN_S = 0.1


def free_core(n_workers: int) -> bool:
    """Whether this process has a core of its own beside ``n_workers`` busy workers."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return n_workers < cores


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
    shared, row, shared_methods = None, 0, ()
    while True:
        try:
            method, args = conn.recv()
        except (EOFError, OSError):  # the parent went away without closing us
            worker.close()
            return
        if method == "close":
            if shared is not None:
                shared.close()
            worker.close()
            conn.send(("ok", None))
            return
        try:
            if method == "_attach":  # (block name, layout, rows, my row, methods)
                name, layout, n_rows, row, shared_methods = args
                shared = SharedArrays(layout, n_rows, name=name, create=False)
                conn.send(("ok", None))
                continue
            result = getattr(worker, method)(*args)
            if shared is not None and method in shared_methods:
                shared.write(row, result)
            conn.send(("ok", result))
        except Exception:  # noqa: BLE001
            conn.send(("error", traceback.format_exc()))


class WorkerPool:
    """``len(worker_kwargs)`` workers; :meth:`call` runs a method on every (or some) of them.

    Args:
        shared: methods whose dict results send their numpy arrays through shared memory
            (read them with :meth:`arrays`); ``shared_float_dtype``: how floats are stored.
        spin: busy-wait for answers (see the module docstring); ``None``: when a core is free.
    """

    def __init__(self, worker_kwargs: list[dict[str, Any]], processes: bool = True,
                 shared: tuple[str, ...] = (), shared_float_dtype: str = "<f4", spin: bool | None = None):
        self.processes = processes
        self.spin = free_core(len(worker_kwargs)) if spin is None else spin
        self.shared_methods, self.shared_float_dtype = tuple(shared), shared_float_dtype
        self._shared: SharedArrays | None = None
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

    def _answer(self, conn):
        if self.spin:  # a poll object made once (Connection.poll builds a selector per call)
            poller = select.poll()
            poller.register(conn.fileno(), select.POLLIN)
            deadline = time.perf_counter() + SPIN_S
            while not poller.poll(0) and time.perf_counter() < deadline:
                pass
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
            results = [getattr(self._local[i], method)(*a) for i, a in zip(which, args, strict=True)]
        else:
            for i, a in zip(which, args, strict=True):
                self._conns[i].send((method, a))
            results = [self._answer(self._conns[i]) for i in which]
        if method in self.shared_methods and (self._shared is None or not self.processes):
            self._write_shared(which, results)
        return results

    def _write_shared(self, which: list[int], results: list[dict[str, Any]]) -> None:
        """Arrays that came through the pipe (the first shared call; the in-process worker)
        into the block, which is created (and the workers attached) on the first call."""
        if self._shared is None:
            layout = array_layout(results[0], self.shared_float_dtype)
            self._shared = SharedArrays(layout, len(self), create=self.processes)
            if self.processes:
                for k, conn in enumerate(self._conns):
                    conn.send(("_attach", (self._shared.name, layout, len(self), k, self.shared_methods)))
                for conn in self._conns:
                    self._answer(conn)
        for k, result in zip(which, results, strict=True):
            self._shared.write(k, result)

    def arrays(self) -> dict[str, np.ndarray]:
        """``[n_workers, ...]`` per array of the last shared call of every worker (a copy)."""
        if self._shared is None:
            raise RuntimeError("no shared method has been called yet")
        return self._shared.snapshot()

    def close(self) -> None:
        if self._shared is not None:
            self._shared.close()
            self._shared = None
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
