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

**Mailboxes.** A message through a pipe takes 70–140 µs to arrive on a virtual machine
(measured: the reader's wake-up), twice per step, and a process woken from ``recv`` then
runs on cold caches. When every process has a core of its own (fewer workers than cores)
and the CPU orders stores (x86-64), each worker instead gets a :class:`Mailbox`: a small
shared-memory block with a sequence number and room for a pickled message each way. Both
sides spin on the other's sequence number for up to :data:`SPIN_S`, then poll it with
growing sleeps; a message too big for the block still goes through the pipe (the mailbox
only rings). One step's round trip costs a few microseconds. Otherwise (more workers than
cores, other CPUs) the pool uses the pipes, and spin-polls them while a core is free.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import platform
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


#: Bytes of pickled message a mailbox carries each way (bigger messages use the pipe).
MAILBOX_BYTES = 1 << 16
#: Longest sleep between two looks at a mailbox once the spin time is over [s].
MAILBOX_MAX_SLEEP_S = 2e-3


def mailboxes_work() -> bool:
    """Whether this CPU makes a store visible to other cores only after the stores before it
    (x86-64's total store order), which the mailbox protocol relies on."""
    return platform.machine().lower() in ("x86_64", "amd64")


class Mailbox:
    """The pool's doorbell to one worker and back, in shared memory (see the module docstring).

    Header ``int64 [sent, sent_len, answered, answered_len]`` and two payload areas. A side
    writes its pickled message, then its length, then bumps its sequence number; the other
    side waits for the number to change. Length ``−1``: the message is in the pipe."""

    def __init__(self, name: str | None = None):
        self._owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=name is None, size=32 + 2 * MAILBOX_BYTES)
        self.header = np.ndarray((4,), np.int64, buffer=self.shm.buf)
        if self._owner:
            self.header[:] = 0
        self.seen = 0  # the worker's last message number

    @property
    def name(self) -> str:
        return self.shm.name

    def _put(self, area: int, conn, message, ring: int, number: int) -> None:
        """Write ``message`` to ``area``, then set ``header[ring] = number``; a message too big
        for the area follows through the pipe after the ring (the reader is waiting for it)."""
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        fits = len(data) <= MAILBOX_BYTES
        if fits:
            start = 32 + area * MAILBOX_BYTES
            self.shm.buf[start:start + len(data)] = data
        self.header[2 * area + 1] = len(data) if fits else -1
        self.header[ring] = number
        if not fits:
            conn.send_bytes(data)

    def _get(self, area: int, conn):
        size = int(self.header[2 * area + 1])
        if size < 0:
            return pickle.loads(conn.recv_bytes())
        start = 32 + area * MAILBOX_BYTES
        return pickle.loads(self.shm.buf[start:start + size])

    def _wait(self, index: int, value: int, still_there) -> None:
        """Until ``header[index] == value``: spin for :data:`SPIN_S`, then sleep between looks
        (``still_there()`` is asked then; it raises when the other side is gone)."""
        header, deadline, nap = self.header, time.perf_counter() + SPIN_S, 5e-5
        while header[index] != value:
            if time.perf_counter() > deadline:
                still_there()
                time.sleep(nap)
                nap = min(2 * nap, MAILBOX_MAX_SLEEP_S)

    # the pool's side
    def post(self, conn, message) -> None:
        self._put(0, conn, message, 0, int(self.header[0]) + 1)

    def receive_answer(self, conn, still_there):
        self._wait(2, self.header[0], still_there)
        return self._get(1, conn)

    # the worker's side
    def receive(self, conn, still_there):
        self._wait(0, self.seen + 1, still_there)
        self.seen += 1
        return self._get(0, conn)

    def answer(self, conn, message) -> None:
        self._put(1, conn, message, 2, self.seen)

    def close(self) -> None:
        if self.header is None:  # closed already
            return
        self.header = None  # no view of the mapping may outlive it
        self.shm.close()
        if self._owner:
            self.shm.unlink()

    def __del__(self):  # a pool garbage-collected without close()
        self.close()


class WorkerError(RuntimeError):
    """A MetaDrive worker raised; the message holds its traceback."""


class WorkerDied(WorkerError):
    """Workers ``which`` died during a call; ``results`` holds every worker's answer (``None``
    for the dead), so that the caller can replace them (:meth:`WorkerPool.restart`) and go on."""

    def __init__(self, message: str, which: list[int], results: list[Any]):
        super().__init__(message)
        self.which, self.results = which, results


WORKER_DIED = "a MetaDrive worker process died (see its output above)"


def _serve(conn, kwargs: dict[str, Any], mailbox_name: str | None = None) -> None:
    from .worker import SlotWorker

    try:
        worker = SlotWorker(**kwargs)
        conn.send(("ok", None))
    except Exception:  # noqa: BLE001 - reported to the parent
        conn.send(("error", traceback.format_exc()))
        return
    mailbox = Mailbox(mailbox_name) if mailbox_name else None
    parent = os.getppid()

    def parent_there():
        if os.getppid() != parent:  # the parent went away without closing us
            raise EOFError

    def receive():
        return mailbox.receive(conn, parent_there) if mailbox else conn.recv()

    def answer(message):
        if mailbox:
            mailbox.answer(conn, message)
        else:
            conn.send(message)

    shared, row, shared_methods = None, 0, ()
    while True:
        try:
            method, args = receive()
        except (EOFError, OSError):
            worker.close()
            return
        if method == "close":
            if shared is not None:
                shared.close()
            worker.close()
            answer(("ok", None))
            if mailbox:
                mailbox.close()
            return
        try:
            if method == "_attach":  # (block name, layout, rows, my row, methods)
                name, layout, n_rows, row, shared_methods = args
                shared = SharedArrays(layout, n_rows, name=name, create=False)
                answer(("ok", None))
                continue
            result = getattr(worker, method)(*args)
            if shared is not None and method in shared_methods:
                shared.write(row, result)
            answer(("ok", result))
        except Exception:  # noqa: BLE001
            answer(("error", traceback.format_exc()))


class WorkerPool:
    """``len(worker_kwargs)`` workers; :meth:`call` runs a method on every (or some) of them.

    Args:
        shared: methods whose dict results send their numpy arrays through shared memory
            (read them with :meth:`arrays`); ``shared_float_dtype``: how floats are stored.
        spin: busy-wait for answers (see the module docstring); ``None``: when a core is free.
        mailboxes: talk through :class:`Mailbox` es (``None``: when spinning, on x86-64).
    """

    def __init__(self, worker_kwargs: list[dict[str, Any]], processes: bool = True,
                 shared: tuple[str, ...] = (), shared_float_dtype: str = "<f4", spin: bool | None = None,
                 mailboxes: bool | None = None):
        self.processes = processes
        self.spin = free_core(len(worker_kwargs)) if spin is None else spin
        use_mailboxes = self.spin and mailboxes_work() if mailboxes is None else mailboxes
        self.shared_methods, self.shared_float_dtype = tuple(shared), shared_float_dtype
        self._shared: SharedArrays | None = None
        if not processes:
            if len(worker_kwargs) != 1:
                raise ValueError("MetaDrive runs one engine per process: processes=False needs num_envs=1")
            from .worker import SlotWorker

            self._local = [SlotWorker(**worker_kwargs[0])]
            return
        self._kwargs, self._use_mailboxes = list(worker_kwargs), use_mailboxes
        self._conns, self._procs, self._mailboxes = [], [], []
        for kw in worker_kwargs:
            for part, value in zip((self._conns, self._procs, self._mailboxes), self._start(kw), strict=True):
                part.append(value)
        for conn in self._conns:  # the start-up answer comes through the pipe
            self._checked(self._received(conn))

    def _start(self, kwargs: dict[str, Any]):
        """A new worker process: ``(connection, process, mailbox or None)``."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        box = Mailbox() if self._use_mailboxes else None
        proc = ctx.Process(target=_serve, args=(child, kwargs, box.name if box else None), daemon=True)
        proc.start()
        return parent, proc, box

    def restart(self, i: int) -> None:
        """Replace worker ``i`` by a new process (the same arguments; attached to the shared
        block): a dead worker's engine and episode are gone, the caller resets the new one."""
        if not self.processes:
            raise WorkerError("an in-process MetaDrive env (processes=false) cannot be restarted")
        proc, conn, box = self._procs[i], self._conns[i], self._mailboxes[i]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10)
        conn.close()
        if box is not None:
            box.close()
        self._conns[i], self._procs[i], self._mailboxes[i] = self._start(self._kwargs[i])
        self._checked(self._received(self._conns[i]))
        if self._shared is not None:
            self._send(i, ("_attach", (self._shared.name, self._shared.layout, len(self), i, self.shared_methods)))
            self._answer(i)

    def __len__(self) -> int:
        return len(self._local) if not self.processes else len(self._conns)

    def _send(self, i: int, message) -> None:
        try:
            if self._mailboxes[i] is not None:
                self._mailboxes[i].post(self._conns[i], message)
            else:
                self._conns[i].send(message)
        except OSError as err:  # a broken pipe: the worker is gone
            raise WorkerError(WORKER_DIED) from err

    def _answer(self, i: int):
        box, conn = self._mailboxes[i], self._conns[i]
        if box is None:
            return self._checked(self._received(conn))

        def still_there():
            if not self._procs[i].is_alive():
                raise WorkerError(WORKER_DIED)
        return self._checked(box.receive_answer(conn, still_there))

    def _received(self, conn):
        if self.spin:  # a poll object made once (Connection.poll builds a selector per call)
            poller = select.poll()
            poller.register(conn.fileno(), select.POLLIN)
            deadline = time.perf_counter() + SPIN_S
            while not poller.poll(0) and time.perf_counter() < deadline:
                pass
        try:
            return conn.recv()
        except (EOFError, OSError) as err:  # closed, or reset by a killed process
            raise WorkerError(WORKER_DIED) from err

    @staticmethod
    def _checked(answer):
        status, value = answer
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
            sent = []
            for i, a in zip(which, args, strict=True):
                try:
                    self._send(i, (method, a))
                    sent.append(i)
                except WorkerError:  # gone already: no answer to wait for
                    pass
            results, error, dead = [], None, []
            for i in which:  # every answer is read, so that none is left for the next call
                try:
                    if i not in sent:
                        raise WorkerError(WORKER_DIED)
                    results.append(self._answer(i))
                except WorkerError as err:
                    results.append(None)
                    if not self._procs[i].is_alive():
                        self._procs[i].join(timeout=1)
                        dead.append(i)
                    else:
                        error = error or err
            if error is not None:
                raise error
            if dead:
                raise WorkerDied(f"{WORKER_DIED}: worker {', '.join(map(str, dead))}", dead, results)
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
                for k in range(len(self)):
                    self._send(k, ("_attach", (self._shared.name, layout, len(self), k, self.shared_methods)))
                for k in range(len(self)):
                    self._answer(k)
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
        for i, proc in enumerate(self._procs):
            try:
                self._send(i, ("close", ()))
                self._answer(i)
            except (BrokenPipeError, EOFError, OSError, WorkerError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for box in self._mailboxes:
            if box is not None:
                box.close()
        self._conns, self._procs, self._mailboxes = [], [], []
