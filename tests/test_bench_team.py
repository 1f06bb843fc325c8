"""bench/bench_team.py's measurement on synthetic traces: hops, the critical path, the real-time factor, CPU;
and runtime/trace.py, which writes what it reads (off unless $PROTEGE_TRACE_DIR is set)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from protege.runtime import trace as trace_mod

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_team.py"
DT = 1.0 / 30.0
MS = 1_000_000  # ns


@pytest.fixture(scope="module")
def bench():
    if not BENCH.exists():  # the wheel's test run has no bench/
        pytest.skip("bench/ is not shipped")
    spec = importlib.util.spec_from_file_location("bench_team", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _traces(ticks: int, late_tank: int) -> dict[str, list[tuple[str, int, int]]]:
    """A 20 ms tick: the imitator's chain through vision is the last, but at tick `late_tank` the tank's ack
    takes 11 ms to come back (the last, then: its chain is the clock's)."""
    sim, vision, imitator, tank = [], [], [], []
    for k in range(ticks + 1):
        b = k * 20 * MS
        ms = round(1000 * k * DT)
        sim += [("begin", k, b), ("step", k, b + 1 * MS), ("render", k, b + 3 * MS), ("frame", k, b + 4 * MS),
                ("clock", k, b + 5 * MS)]
        vision += [("frame_in_ms", ms, b + 6 * MS), ("detected_ms", ms, b + 10 * MS),
                   ("published_ms", ms, b + 11 * MS), ("tick_in", k, b + 6 * MS), ("ack", k, b + 11 * MS)]
        imitator += [("tick_in", k, b + 6 * MS), ("hold", k, b + 6 * MS), ("det_in_ms", ms, b + 12 * MS),
                     ("det_done_ms", ms, b + 14 * MS), ("ack", k, b + 14 * MS + MS // 2)]
        tank += [("tick_in", k, b + 6 * MS), ("det_in_ms", ms, b + 12 * MS), ("ack", k, b + 7 * MS)]
        sim += [("ack_in/vision-main", k, b + 12 * MS), ("ack_in/imitator", k, b + 15 * MS),
                ("ack_in/tank", k, b + (18 if k == late_tank else 8) * MS)]
        # a re-sent tick's second ack is no hop: the first one counts
        tank.append(("ack", k, b + 19 * MS))
    return {"sim": sim, "vision-main": vision, "imitator": imitator, "tank": tank}


def test_hops_critical_path_and_real_time_factor(bench) -> None:
    r = bench.analyse(_traces(100, late_tank=50), DT, skip=0)
    assert r["ticks"] == 100
    assert r["rtf"] == pytest.approx(DT / 0.020)
    assert r["tick_ms"]["p50"] == pytest.approx(20.0)
    hops = r["hops"]
    assert hops["sim: render + encode"]["p50"] == pytest.approx(2.0)
    assert hops["vision-main: frame transport + decode"]["p50"] == pytest.approx(2.0)
    assert hops["vision-main: detect"]["p50"] == pytest.approx(4.0)
    assert hops["imitator: detections transport"]["p50"] == pytest.approx(1.0)
    assert hops["imitator: handling to ack"]["p50"] == pytest.approx(8.5)
    assert hops["tank: ack transport"]["p50"] == pytest.approx(1.0)
    assert hops["tank: ack transport"]["p99"] > 1.0  # the one late ack shows in the tail, not the median
    assert r["last_acker"] == {"imitator": pytest.approx(0.99), "tank": pytest.approx(0.01)}
    path = r["critical_path_ms"]
    # 99 ticks through the imitator's chain, one through the tank's: the means add up to the mean tick
    assert sum(path.values()) == pytest.approx(r["tick_ms"]["mean"])
    assert path["vision detect"] == pytest.approx(4.0 * 0.99)
    assert path["member handles detections"] == pytest.approx(2.0 * 0.99)
    assert path["clock transport"] == pytest.approx(1.0 * 0.01)
    assert path["ack transport"] == pytest.approx(0.5 * 0.99 + 11.0 * 0.01)
    assert path["sim wakes"] == pytest.approx(5.0 * 0.99 + 2.0 * 0.01)


def test_missing_hops_and_start_up_are_left_out(bench) -> None:
    traces = _traces(60, late_tank=-1)
    traces["vision-main"] = [row for row in traces["vision-main"] if row[0] != "detected_ms" or row[1] != 1000]
    r = bench.analyse(traces, DT, skip=20)
    assert r["ticks"] == 40
    assert r["hops"]["vision-main: detect"]["n"] == 39  # the frame of tick 30 (t = 1000 ms) has no detection
    assert r["hops"]["sim: physics + referee"]["n"] == 40
    assert math.isnan(bench.percentile([], 50))
    assert bench.percentile([1.0, 2.0, 3.0, 4.0], 50) == pytest.approx(2.5)


def test_cpu_share_per_process_name(bench) -> None:
    samples = {1: [(0.0, 10.0), (1.0, 10.5), (2.0, 11.0)], 2: [(0.0, 1.0), (2.0, 1.2)], 3: [(0.0, 5.0)]}
    shares = bench.cpu_shares(samples, {1: "sim", 2: "tank"}, 0.0, 2.0)
    assert shares == {"sim": pytest.approx(0.5), "tank": pytest.approx(0.1)}  # one sample: no rate


def test_trace_is_off_without_its_variable_and_reads_back_what_it_wrote(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv(trace_mod.TRACE_ENV, raising=False)
    assert trace_mod.tracer("nobody") is None
    monkeypatch.setenv(trace_mod.TRACE_ENV, str(tmp_path))
    monkeypatch.setattr(trace_mod, "_traces", {})
    t = trace_mod.tracer("sim")
    assert t is not None and trace_mod.tracer("sim") is t
    for k in range(trace_mod.FLUSH_ROWS + 3):  # one flush on the way, the rest at flush()
        t.mark("clock", k)
    assert len(trace_mod.read_trace(tmp_path / "sim.trace")) == trace_mod.FLUSH_ROWS
    t.flush()
    with open(tmp_path / "sim.trace", "a") as f:
        f.write("clock 9")  # a torn last line, as a killed node leaves it
    rows = trace_mod.read_trace(tmp_path / "sim.trace")
    assert [k for _, k, _ in rows] == list(range(trace_mod.FLUSH_ROWS + 3))
    assert all(b[2] >= a[2] for a, b in zip(rows, rows[1:]))
