"""``protege model``: ask every imitator for its repertoire, LPs and accuracies (its model queryable).

The reader of ``imitator/<id>/model`` (docs/protocol.md): a table like ``ros2 param dump``, or ``--json``.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from ..runtime.messages import DecodeError, ImitatorModel
from ..runtime.zconfig import ZenohSettings, client_settings_for, find_team, open_session


def query_models(settings: ZenohSettings, selector: str, timeout: float) -> list[tuple[str, ImitatorModel | str]]:
    """Ask every imitator matching `selector`: (key, its model, or why its reply could not be read)."""
    out: list[tuple[str, ImitatorModel | str]] = []
    with open_session(settings) as session:
        for reply in session.get(selector, timeout=timeout):
            if reply.ok is None:
                out.append(("", f"error reply: {reply.err.payload.to_string()}"))
                continue
            key = str(reply.ok.key_expr)
            try:
                out.append((key, ImitatorModel.decode(reply.ok.payload.to_bytes())))
            except DecodeError as exc:
                out.append((key, f"unreadable reply: {exc}"))
    return out


def _rate(right: int, total: int) -> str:
    return f"{right}/{total} ({100.0 * right / total:.0f}%)" if total else "-"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def format_model(m: ImitatorModel, key: str = "") -> str:
    """A short readable dump of one imitator's repertoire (like ``ros2 param dump``)."""
    main = next((t for t in m.models if t.name == "main"), None)
    held = "" if main is None else f", {_count(len(main.items), 'behaviour')}{' yet' if not main.items else ''}"
    lines = [f"{key or m.imitator}:",
             f"  mode {m.mode}, repertoire mode {m.repertoire}{held}, t {m.t:.1f} s, "
             f"{_count(m.episodes_played, 'episode')} played",
             f"  primitives: {', '.join(m.primitives) or '-'}"]
    state = m.state_path or "not saved"
    if m.state_path:
        state += f" ({m.saves} saves this run{', resumed from ' + m.resumed_from if m.resumed_from else ''})"
    lines.append(f"  state: {state}")
    if not m.learning:
        lines.append("  learning: off (nothing learned: acting uses the primitives only)")
        return "\n".join(lines)
    lines.append("  lp: " + ("  ".join(f"{d} {v:.3f}" for d, v in sorted(m.lp.items(), key=lambda kv: -kv[1]))
                             or "-"))
    lines.append("  accuracy (own model | main model): " + ("; ".join(
        f"{a.demonstrator} {_rate(a.right, a.total)} | {_rate(a.main_right, a.main_total)}" for a in m.accuracy)
        or "-"))
    lines.append("  counts: " + " ".join(f"{k} {v}" for k, v in m.counts.items()))
    by = ", ".join(f"{k} {v}" for k, v in sorted(m.gaps.by.items(), key=lambda kv: -kv[1]))
    lines.append(f"  gaps: {m.gaps.seen} seen, {m.gaps.bridged} bridged{' (' + by + ')' if by else ''}, "
                 f"{m.gaps.unbridged} unbridged; {m.experiences} experiences")
    for table in m.models:
        lines.append(f"  model {table.name}: {table.matrix_size}x{table.matrix_size} matrix, "
                     f"{_count(len(table.items), 'behaviour')}")
        if not table.items:
            continue
        width = max(len(i.name) for i in table.items)
        lines.append(f"    {'behaviour':{width}s}  perm   flag  source      uses  useful  primitives")
        for i in table.items:
            flag = "P" if i.permanent else ("C" if i.candidate else "-")
            seq = " ".join(i.primitives) + (" (x k: " + ", ".join(f"{k}:{n}" for k, n in i.ks.items()) + ")"
                                            if i.repeat else "")
            lines.append(f"    {i.name:{width}s}  {i.permanency:5.3f}  {flag:4s}  {i.source or '-':10s}  "
                         f"{i.uses:4d}  {i.usefulness:6.3f}  {seq}")
    lines.append("  (flag P = permanent, C = candidate buffer, - = learning)")
    return "\n".join(lines)


def model_command(args: Any) -> int:
    """``protege model``: query ``imitator/<id>/model`` and print the replies (a table, or ``--json``)."""
    team = find_team(args.team)
    selector = f"{team.prefix}/imitator/{args.imitator}/model"
    settings = getattr(args, "zenoh_settings", None) or client_settings_for(
        args.router, getattr(args, "zenoh_config", None), fail_fast=True)
    print(f"protege model: asking {selector} via {settings.where()}; {team.describe()}", file=sys.stderr, flush=True)
    replies = query_models(settings, selector, args.timeout)
    if not replies:
        print(f"protege model: no imitator answered on {selector} within {args.timeout:g} s "
              f"(is a team running there? --team, --imitator, --router choose another)", file=sys.stderr)
        return 1
    bad = [(k, r) for k, r in replies if isinstance(r, str)]
    good = [(k, r) for k, r in replies if not isinstance(r, str)]
    for key, why in bad:
        print(f"protege model: {key or selector}: {why}", file=sys.stderr)
    if args.json:
        for key, m in good:
            print(json.dumps({"key": key, **m.to_dict()}))
    else:
        print("\n\n".join(format_model(m, key) for key, m in good))
    return 0 if good else 1
