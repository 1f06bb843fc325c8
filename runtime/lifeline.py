"""A child process that ends with the process that started it, even when that one dies by kill -9."""

from __future__ import annotations

import ctypes
import os
import threading
from typing import Callable

#: Seconds between checks that the parent still lives.
PARENT_CHECK = 0.5
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def end_with_parent(parent: int, signum: int, on_gone: Callable[[], None], *,
                    stop: threading.Event | None = None) -> None:
    """Have the kernel send `signum` to this process when its parent dies, where it can (Linux), and watch the
    parent pid everywhere (it also covers a parent dying before the signal was set): `on_gone` is called once,
    on the watch's thread, when the parent `parent` is gone. Setting `stop` ends the watch."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the watch does it
    stop = stop or threading.Event()

    def watch() -> None:
        while not stop.wait(PARENT_CHECK):
            if os.getppid() != parent:
                on_gone()
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
