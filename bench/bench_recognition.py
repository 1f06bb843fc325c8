"""Benchmark of primitive recognition: accuracy, segmentation quality, online cost, HMM scoring speed.

    .venv/bin/python bench/bench_recognition.py [--quick] [--seed N]

Data is synthetic (agents/recognition/synthetic.py: the wheeled profile's
primitives as per-frame nominal change + gaussian noise at 30 fps; gaps are
sideways motion the wheeled robot cannot make), so the recogniser is measured
apart from vision; bench/bench_pipeline.py measures it on rendered frames
through the vision pipeline. The entry point is
``protege.agents.recognition.evaluation.evaluate(self_data, demo_streams)``:
any self-observation pose streams and labelled demonstrator streams can be
passed instead (see ``run``).

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.evaluation import TruthStream, evaluate
from protege.agents.recognition.features import pose_changes
from protege.agents.recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from protege.agents.recognition.segmenter import SegmenterParams
from protege.hardware.profiles import profile


def synthetic_inputs(executions: int, pieces: int, demonstrators: int, seed: int,
                     p: syn.SyntheticParams = syn.SyntheticParams()):
    rng = np.random.default_rng(seed)
    body = profile("wheeled")
    self_data = syn.self_observation(body, executions, rng, p)
    demos = {}
    for k in range(demonstrators):
        st = syn.demo_stream(body, syn.random_pieces(body, pieces, rng), rng, p)
        demos[f"demo{k}"] = TruthStream(st.poses, st.labels)
    return self_data, demos


def scoring_speed(rec: PrimitiveRecognizer, demos: dict[str, TruthStream], n_windows: int, length: int,
                  hmmlearn_windows: int) -> dict:
    """Our stacked scoring vs hmmlearn's CategoricalHMM.score on the same windows and models."""
    codes = np.concatenate([rec.encode(pose_changes(d.poses, rec.frame)) for d in demos.values()])
    rng = np.random.default_rng(0)
    starts = rng.integers(0, codes.shape[0] - length, n_windows)
    windows = np.stack([codes[s: s + length] for s in starts])
    P = rec.bank.n_models
    rec.bank.loglik(windows[:10])
    t0 = time.perf_counter()
    ours = rec.bank.loglik(windows)
    ours_s = time.perf_counter() - t0
    out = {"windows": n_windows, "window_frames": length, "models": P,
           "ours_us_per_window_model": ours_s / (n_windows * P) * 1e6}
    try:
        from hmmlearn.hmm import CategoricalHMM
    except ImportError:  # reference only; not a runtime dependency
        out["hmmlearn"] = "not installed"
        return out
    refs = []
    for p in range(P):
        m = CategoricalHMM(n_components=rec.bank.pi.shape[1], n_features=rec.n_symbols, init_params="", params="")
        m.startprob_, m.transmat_, m.emissionprob_ = rec.bank.pi[p], rec.bank.A[p], rec.bank.B[p]
        refs.append(m)
    k = min(hmmlearn_windows, n_windows)
    t0 = time.perf_counter()
    theirs = np.array([[refs[p].score(windows[i].reshape(-1, 1)) for i in range(k)] for p in range(P)])
    each_s = time.perf_counter() - t0
    X = windows.reshape(-1, 1)
    lengths = [length] * n_windows
    t0 = time.perf_counter()
    for p in range(P):
        refs[p].score(X, lengths)  # one call per model, all windows (returns only their sum)
    batch_s = time.perf_counter() - t0
    rel = np.max(np.abs(theirs - ours[:, :k]) / np.abs(theirs))
    out.update({
        "hmmlearn_us_per_window_model": each_s / (k * P) * 1e6,
        "hmmlearn_batched_us_per_window_model": batch_s / (n_windows * P) * 1e6,
        "speedup_vs_hmmlearn_score": (each_s / (k * P)) / (ours_s / (n_windows * P)),
        "speedup_vs_hmmlearn_batched": batch_s / ours_s,
        "max_rel_diff_vs_hmmlearn": float(rel),
    })
    return out


def run(self_data, demos, *, quick: bool = False) -> dict:
    """All figures for one data set: robot frame (default), greedy decoding, world-frame ablation."""
    results: dict = {}
    t0 = time.perf_counter()
    rec = PrimitiveRecognizer.fit_poses(self_data, RecognizerParams())
    robot_train = time.perf_counter() - t0
    results["robot"] = evaluate(self_data, demos, recognizer=rec)
    results["robot"]["train_seconds"] = robot_train
    results["robot_greedy"] = evaluate(self_data, demos, recognizer=rec,
                                       segmenter_params=SegmenterParams(lookahead_frames=0))
    t0 = time.perf_counter()
    world = PrimitiveRecognizer.fit_poses(self_data, RecognizerParams(frame="world"))
    world_train = time.perf_counter() - t0
    results["world"] = evaluate(self_data, demos, recognizer=world)
    results["world"]["train_seconds"] = world_train
    results["scoring"] = scoring_speed(rec, demos, n_windows=500 if quick else 4000, length=int(
        round(max(s.mean_frames for s in rec.summaries.values()))), hmmlearn_windows=100 if quick else 400)
    return results


def _fmt(v, pct=False):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{100 * v:.1f} %" if pct else f"{v:.3g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller data set (seconds, not tens of seconds)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    execs, pieces = (60, 60) if args.quick else (150, 250)
    t0 = time.perf_counter()
    self_data, demos = synthetic_inputs(execs, pieces, 4, args.seed)
    t1 = time.perf_counter()
    res = run(self_data, demos, quick=args.quick)
    train_s = res["robot"]["train_seconds"]
    # robustness: the same pipeline with vision-like per-pose noise (2 mm, 0.02 rad) on top
    noisy_self, noisy_demos = synthetic_inputs(execs, pieces, 4, args.seed, syn.SyntheticParams(pose_noise=0.002))
    res["robot_noisy"] = evaluate(noisy_self, noisy_demos)

    rows = [("robot frame", res["robot"]), ("robot, greedy (lookahead 0)", res["robot_greedy"]),
            ("world frame (ablation)", res["world"]), ("robot, +2 mm pose noise", res["robot_noisy"])]
    print(f"primitive recognition bench: synthetic wheeled data, {execs} self executions per primitive, "
          f"4 demonstrators x {pieces} pieces, seed {args.seed}")
    head = ("variant", "held-out acc", "frame acc", "segment acc", "boundary err (fr)", "gap frac (true)",
            "gap P/R", "idle R", "us/frame/demo", "frames/s all 4 demos")
    print(" | ".join(head))
    for name, r in rows:
        o = r["overall"]
        fps = r["frames_total"] / r["segment_seconds"]
        true_gap = np.mean([m["gap_fraction_true"] for m in r["per_demonstrator"].values()])
        print(" | ".join([
            name, _fmt(r["heldout_accuracy"], True), _fmt(o["frame_accuracy"], True),
            _fmt(o["segment_accuracy"], True), _fmt(o["boundary_error_frames"]),
            f"{_fmt(o['gap_fraction'], True)} ({_fmt(true_gap, True)})",
            f"{_fmt(o['gap_precision'], True)}/{_fmt(o['gap_recall'], True)}", _fmt(o["idle_recall"], True),
            f"{r['us_per_frame_per_demo']:.0f}", f"{fps:.0f}"]))
    print(f"held-out confusion (robot frame, rows true {res['robot']['primitives']}): "
          f"{res['robot']['heldout_confusion']}")
    print(f"held-out confusion (world frame): {res['world']['heldout_confusion']}")
    sc = res["scoring"]
    print(f"HMM scoring, {sc['windows']} windows x {sc['models']} models, {sc['window_frames']} frames: "
          f"ours {sc['ours_us_per_window_model']:.2f} us/window/model")
    if "speedup_vs_hmmlearn_score" in sc:
        print(f"  hmmlearn score() per window {sc['hmmlearn_us_per_window_model']:.1f} us -> ours "
              f"{sc['speedup_vs_hmmlearn_score']:.0f}x faster; hmmlearn one batched call "
              f"{sc['hmmlearn_batched_us_per_window_model']:.2f} us -> ours {sc['speedup_vs_hmmlearn_batched']:.1f}x; "
              f"max rel. diff {sc['max_rel_diff_vs_hmmlearn']:.1e}")
    print(f"training {train_s:.2f} s; data generation {t1 - t0:.2f} s")
    goals = {"heldout_accuracy>=0.98": res["robot"]["heldout_accuracy"] >= 0.98,
             "online_us_per_frame_per_demo<1000": res["robot"]["us_per_frame_per_demo"] < 1000}
    print("goals: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in goals.items()))
    summary = {
        "bench": "recognition", "data": "synthetic", "quick": args.quick, "seed": args.seed,
        "heldout_accuracy": res["robot"]["heldout_accuracy"],
        "heldout_accuracy_world": res["world"]["heldout_accuracy"],
        "robot": res["robot"]["overall"], "robot_greedy": res["robot_greedy"]["overall"],
        "world": res["world"]["overall"], "robot_noisy": res["robot_noisy"]["overall"],
        "heldout_accuracy_noisy": res["robot_noisy"]["heldout_accuracy"],
        "us_per_frame_per_demo": res["robot"]["us_per_frame_per_demo"],
        "frames_per_s_4_demos": res["robot"]["frames_total"] / res["robot"]["segment_seconds"],
        "train_seconds": train_s, "scoring": sc, "goals_met": goals,
    }
    print(json.dumps(summary, default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
