"""Per-tick timestamps of a node's hops, for bench/bench_team.py: off unless ``$PROTEGE_TRACE_DIR`` is set.

Why files and not zenoh: the measurement must not add traffic to the links it
measures, and the bench that reads it opens no zenoh at all (it starts the
team through ``protege launch``). Each traced process appends lines
``<event> <tick> <monotonic ns>`` to ``<dir>/<node>.trace``; CLOCK_MONOTONIC is
one clock for every process of a host, so the hops of one tick can be put end
to end across processes. Rows are buffered and written every
:data:`FLUSH_ROWS` rows and at exit; a node killed with SIGKILL loses at most
that many.

With the variable unset, :func:`tracer` returns None and callers skip the
call: tracing costs one attribute test per hop when it is off.
"""

from __future__ import annotations

import atexit
import os
import threading
import time
from pathlib import Path

#: Environment variable naming the directory the traces go to (unset: no tracing).
TRACE_ENV = "PROTEGE_TRACE_DIR"
#: Rows buffered before they are written.
FLUSH_ROWS = 2048


class Trace:
    """One process's trace file: :meth:`mark` records that `event` of `tick` happened now."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._rows: list[tuple[str, int, int]] = []
        self._lock = threading.Lock()  # marks come from the node's thread and, rarely, zenoh's
        path.parent.mkdir(parents=True, exist_ok=True)
        atexit.register(self.flush)

    def mark(self, event: str, tick: int) -> None:
        row = (event, tick, time.monotonic_ns())
        with self._lock:
            self._rows.append(row)
            if len(self._rows) < FLUSH_ROWS:
                return
            rows, self._rows = self._rows, []
        self._write(rows)

    def flush(self) -> None:
        with self._lock:
            rows, self._rows = self._rows, []
        self._write(rows)

    def _write(self, rows: list[tuple[str, int, int]]) -> None:
        if rows:
            with open(self.path, "a") as f:
                f.writelines(f"{e} {k} {t}\n" for e, k, t in rows)


_traces: dict[str, Trace] = {}


def tracer(node: str) -> Trace | None:
    """The trace of node `node` when ``$PROTEGE_TRACE_DIR`` is set, else None (one per node and process)."""
    folder = os.environ.get(TRACE_ENV)
    if not folder:
        return None
    if node not in _traces:
        _traces[node] = Trace(Path(folder) / f"{node}.trace")
    return _traces[node]


def flush_traces() -> None:
    """Write every open trace's buffered rows now (what a process about to ``os._exit`` does)."""
    for trace in list(_traces.values()):
        trace.flush()


def read_trace(path: Path) -> list[tuple[str, int, int]]:
    """The rows of one trace file, (event, tick, ns); a torn last line (a killed node) is skipped."""
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3:
            try:
                rows.append((parts[0], int(parts[1]), int(parts[2])))
            except ValueError:
                continue
    return rows
