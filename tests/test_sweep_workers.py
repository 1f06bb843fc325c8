"""`--jobs N` workers end with the run that started them, even when it is killed with SIGKILL."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from conftest import node_env, wait_until


def _gone(pid: int) -> bool:
    """No such process, or only its zombie (nobody here reaps an orphan's exit status)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_the_workers_of_a_killed_run_end_with_it():
    driver = textwrap.dedent("""
        import os, signal, time
        from protege.experiment.sweep import Jobs
        jobs = Jobs(2)
        started = [jobs.pool.submit(os.getpid) for _ in range(2)]
        busy = [jobs.pool.submit(time.sleep, 120) for _ in range(2)]  # parts a killed run leaves running
        assert {f.result() for f in started} <= set(jobs.pool._processes)
        print(" ".join(map(str, sorted(jobs.pool._processes))), flush=True)  # every worker's pid
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", driver], capture_output=True, text=True, timeout=120,
                          env=node_env("unused"))
    assert proc.returncode == -9, proc.stderr
    pids = [int(p) for p in proc.stdout.split()]
    assert pids, proc.stderr
    assert wait_until(lambda: all(_gone(p) for p in pids), 30), [p for p in pids if not _gone(p)]
