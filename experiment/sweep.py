"""Running the protocol's parts: one after another, in this machine's processes, or on a Ray cluster.

Every seed's demonstrations come first; once they are in, each agent's evaluation of that seed is a part of its
own (experiment/parts.py), independent of the others. A backend runs parts and hands back what each made; the
driver (:func:`run_parts`) schedules them as their inputs become available and saves each finished part where a
resumed run will find it. The same part gives the same payload whoever runs it (tests/test_sweep.py).

* ``serial`` — in this process, in order;
* ``jobs`` (``--jobs N``) — N worker processes on this machine (spawned fresh: zenoh is never forked);
* ``ray`` (``--cluster ADDRESS``, ``pip install 'protege[cluster]'``) — one Ray task per part, on the cluster
  at ADDRESS (``local`` starts one here). Parts carry their inputs and return their payloads through Ray's
  object store: workers need the protege package installed, not the run folder.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Protocol

from ..runtime.lifeline import end_with_parent
from .parts import PartJob, PartOutput, run_part


class Backend(Protocol):
    """Runs parts; :meth:`submit` returns a handle that :meth:`wait_any` later gives back with its output."""

    def submit(self, job: PartJob) -> Any: ...

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, PartOutput]]: ...

    def close(self) -> None: ...


class Serial:
    """Every part in this process, when it is waited for: a seed's parts before the next seed's (its
    demonstrations first), so the first seed's figures are complete early."""

    def __init__(self, out: Callable[[str], None] | None = print, progress: Any = None) -> None:
        self.out = out
        self.progress = progress  # the driver's: every episode line says what remains
        self._jobs: dict[int, PartJob] = {}
        self._count = 0

    def submit(self, job: PartJob) -> Any:
        self._count += 1
        self._jobs[self._count] = job
        return self._count

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, PartOutput]]:
        first = min(handles, key=lambda h: (self._jobs[h].seed, self._jobs[h].part != "demonstrations", h))
        return [(first, run_part(self._jobs.pop(first), self.out, self.progress))]

    def close(self) -> None:
        self._jobs.clear()


def _end_with_driver(driver: int) -> None:
    """A worker's initializer: the worker ends when the run that started it does, even by kill -9 (its part's
    payload has nobody to go to, and a resumed run plays the part again)."""
    end_with_parent(driver, signal.SIGKILL, lambda: os._exit(1))


def _run_quietly_prefixed(job: PartJob) -> PartOutput:
    """A worker's part: its progress lines go to the worker's stdout (the terminal the run was started from)."""
    return run_part(job, lambda line: print(line, flush=True))


class Jobs:
    """N worker processes on this machine, spawned fresh (a process that opened zenoh is never forked); they
    end with the run, however it ends."""

    def __init__(self, workers: int) -> None:
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_end_with_driver, initargs=(os.getpid(),))

    def submit(self, job: PartJob) -> Future:
        return self.pool.submit(_run_quietly_prefixed, job)

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, PartOutput]]:
        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


class RayCluster:
    """One Ray task per part on the cluster at `address` ("local": a Ray instance started here)."""

    def __init__(self, address: str, workers: int = 0) -> None:
        try:
            import ray
        except ImportError:
            raise RuntimeError("--cluster needs Ray: pip install 'protege[cluster]'") from None
        self.ray = ray
        if not ray.is_initialized():
            if address == "local":
                ray.init(num_cpus=workers or None, include_dashboard=False, log_to_driver=True)
            else:
                ray.init(address=address, log_to_driver=True)
        self._remote = ray.remote(_run_quietly_prefixed)

    def submit(self, job: PartJob) -> Any:
        return self._remote.remote(job)

    def wait_any(self, handles: list[Any]) -> list[tuple[Any, PartOutput]]:
        done, _ = self.ray.wait(handles, num_returns=1)
        return [(h, self.ray.get(h)) for h in done]

    def close(self) -> None:
        pass  # a cluster outlives the run; a local one ends with this process


def backend_for(jobs: int, cluster: str, out: Callable[[str], None] | None = print, progress: Any = None) -> Backend:
    """The backend the settings ask for."""
    if cluster:
        return RayCluster(cluster, jobs if jobs > 1 else 0)
    if jobs > 1:
        return Jobs(jobs)
    return Serial(out, progress)


def run_parts(backend: Backend, ready: Iterable[PartJob],
              on_done: Callable[[PartJob, PartOutput], Iterable[PartJob]]) -> None:
    """Run `ready` parts and every part `on_done` makes ready once a part finished, until none is left."""
    pending: dict[Any, PartJob] = {}
    for job in ready:
        pending[backend.submit(job)] = job
    try:
        while pending:
            for handle, output in backend.wait_any(list(pending)):
                job = pending.pop(handle)
                for nxt in on_done(job, output):
                    pending[backend.submit(nxt)] = nxt
    finally:
        backend.close()
