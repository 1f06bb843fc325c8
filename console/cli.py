"""The ``protege`` command line.

Subcommands: launch, check, router, spy, hz, nodes, keys, show, pub, record, replay, view, secure, learn-self, model, experiment, calibrate, calibrate-intrinsics,
vision.
Tools that talk to a running team find its router like every protege client
(:func:`protege.runtime.zconfig.find_router`): ``--router``, else a zenoh config
file (``--zenoh-config`` / ``ZENOH_CONFIG``), else ``PROTEGE_ROUTER``, else
``runs/latest/endpoint`` written by the launcher, else ``tcp/127.0.0.1:7447``;
they print which one they took.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from ..runtime.config import ConfigError
from ..runtime.zconfig import CONFIG_ENV, ZenohConfigError, ZenohSettings, client_settings_for

if TYPE_CHECKING:
    from ..vision_server.pipeline import VisionConfig
    from .team import Team


def _settings(args: argparse.Namespace) -> ZenohSettings:
    settings = client_settings_for(args.router, getattr(args, "zenoh_config", None))
    print(f"protege {args.command}: connecting to {settings.where()}", file=sys.stderr, flush=True)
    args.zenoh_settings = settings  # for the one-line "no team" message in main
    return settings


def _no_team(settings: ZenohSettings | None) -> str:
    """One line for a router that is not there: where we looked and which rule sent us there."""
    if settings is None:
        return "no router reachable: is the team running?"
    if settings.config_file:
        return f"no team at the endpoints of {settings.config_file}: is it running?"
    choice = settings.router
    where = ", ".join(settings.connect) or "no endpoint"
    if choice is None:
        return f"no team at {where}: is it running?"
    found = {"argument": "given with --router", "environment": "found in $PROTEGE_ROUTER",
             "latest-run": f"found in {choice.detail}",
             "default": f"the default (no --router, $PROTEGE_ROUTER unset, no {choice.detail})"}[choice.source]
    return f"no team at {where}, {found}: is it running?"


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--router", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", help=f"a zenoh config file (replaces the defaults; also ${CONFIG_ENV})")


def _add_team_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--team", default=os.environ.get("PROTEGE_TEAM", "soccer"),
                   help="the team's name, its keys' second chunk (default $PROTEGE_TEAM, else soccer)")


def _team_prefix(args: argparse.Namespace) -> str:
    return f"protege/{args.team}"


def cmd_launch(args: argparse.Namespace) -> int:
    from .launcher import LaunchError, Launcher
    from .team import load_team

    overrides = list(args.set or [])
    config = args.zenoh_config or os.environ.get(CONFIG_ENV)
    if config:
        overrides.append(f"zenoh.config={json.dumps(config)}")
    team = load_team(args.team_file, overrides)
    if not _report_problems(team, "launch"):
        return 2
    try:
        launcher = Launcher(team, Path(args.run_dir) if args.run_dir else None,
                            only=_names(args.only), exclude=_names(args.exclude))
        result = launcher.run(duration=args.duration)
    except LaunchError as exc:
        print(f"protege launch: {exc}", file=sys.stderr)
        return 1
    return result.exit_code


def _names(values: list[str] | None) -> list[str] | None:
    """--only a,b --only c -> [a, b, c] (None when not given)."""
    return None if not values else [n for v in values for n in v.split(",") if n]


def _report_problems(team: "Team", command: str) -> bool:
    """Print every problem the nodes' loaders find (each at its team-file field); True when there are none."""
    problems = team.check()
    for problem in problems:
        print(f"protege {command}: {problem}", file=sys.stderr)
    if problems:
        print(f"protege {command}: {len(problems)} problem(s) in {team.source or 'the team'}; nothing started",
              file=sys.stderr)
    return not problems


def cmd_check(args: argparse.Namespace) -> int:
    from .team import load_team

    team = load_team(args.team_file, args.set or [])
    if not _report_problems(team, "check"):
        return 2
    for spec in team.node_specs():
        flags = " ".join(f for f, on in (("lockstep", spec.lockstep), ("main", spec.main)) if on)
        print(f"{spec.name:16s} python -m {spec.module:34s} restart={spec.policy.restart} "
              f"max={spec.policy.max_restarts} required={spec.policy.required} {flags}")
    for rid, robot in team.robots.items():  # after every --set: what each robot will be
        options = f" {json.dumps(robot.adapter_options, sort_keys=True)}" if robot.adapter_options else ""
        skill = "(learns by watching)" if robot.role == "imitator" else robot.skill
        print(f"robot {rid:10s} body={robot.body:9s} hat={robot.hat:<3d} adapter={robot.adapter}{options} "
              f"skill={skill}")
    print(f"team {team.name}: {len(team.robots)} robots, clock {team.clock.mode}, OK")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from ..runtime.router import cli

    argv = [] if args.listen is None else sum((["--listen", e] for e in args.listen), [])
    if args.zenoh_config:
        argv += ["--zenoh-config", args.zenoh_config]
    return cli(argv)


def cmd_spy(args: argparse.Namespace) -> int:
    from .tools import spy, team_keyexprs

    keyexpr = args.keyexpr or team_keyexprs(_team_prefix(args), camera=args.camera)
    fields = [f for v in args.fields or [] for f in v.split(",") if f] or None
    try:
        spy(_settings(args), keyexpr, count=args.count, duration=args.duration, fields=fields, as_json=args.json)
    except KeyboardInterrupt:
        pass
    return 0


def cmd_hz(args: argparse.Namespace) -> int:
    from .tools import hz, team_keyexprs

    keyexpr = args.keyexpr or team_keyexprs(_team_prefix(args), camera=args.camera)
    try:
        hz(_settings(args), keyexpr, window=args.window, duration=args.duration, wall=args.wall)
    except KeyboardInterrupt:
        pass
    return 0


def cmd_nodes(args: argparse.Namespace) -> int:
    from .tools import nodes

    table = nodes(_settings(args), _team_prefix(args))
    return 0 if table else 1


def cmd_pub(args: argparse.Namespace) -> int:
    from .tools import PubError, build_message, check_key, kind_type, pub

    try:  # the kind, then whether the key carries it, then the fields
        kind_type(args.kind)
        note = check_key(args.key, args.kind)
        message = build_message(args.kind, args.fields)
    except PubError as exc:
        print(f"protege pub: {exc}", file=sys.stderr)
        return 2
    if note:
        print(f"protege pub: {note}", file=sys.stderr)
    sent = pub(_settings(args), args.key, message, count=args.count, rate=args.rate)
    print(f"protege pub: {sent} x {message.KIND} on {args.key}", file=sys.stderr)
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    from .tools import keys

    table = keys(_settings(args), _team_prefix(args), listen=args.listen, camera=args.camera)
    return 0 if table else 1


def cmd_show(args: argparse.Namespace) -> int:
    from .tools import show

    info = show(_settings(args), _team_prefix(args), args.node, listen=args.listen)
    return 0 if info else 1


def cmd_view(args: argparse.Namespace) -> int:
    from .view import ViewParams, serve

    serve(_settings(args), _team_prefix(args), params=ViewParams(port=args.port))
    return 0


def cmd_can_dbc(args: argparse.Namespace) -> int:
    from .tools import can_dbc

    text = can_dbc(args.node or None)
    if args.out:
        Path(args.out).write_text(text)
        print(f"protege can-dbc: {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from .record import record

    out = Path(args.out or f"runs/{args.team}-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    settings = _settings(args)
    print(f"protege record: to {out} (Ctrl-C stops)", file=sys.stderr, flush=True)
    stats = record(settings, out, args.keyexpr, team=args.team, camera=args.camera, foxglove=args.foxglove,
                   count=args.count,
                   duration=args.duration, progress=sys.stderr)
    print(f"protege record: {stats.summary()}")
    return 0 if stats.messages else 1


def cmd_replay(args: argparse.Namespace) -> int:
    from .record import RecordParams, check_recording, recorded_count, replay

    if not Path(args.file).is_file():
        print(f"protege replay: no recording at {args.file}", file=sys.stderr)
        return 2
    problem = check_recording(args.file)
    if problem:
        print(f"protege replay: {args.file} {problem}", file=sys.stderr)
        return 2
    settings = _settings(args)
    total = recorded_count(args.file)
    speed = RecordParams.speed if args.speed is None else args.speed
    pace = "as fast as possible" if speed <= 0 else f"at {speed:g}x the recorded pace"
    if not args.step:
        print(f"protege replay: {args.file}, {'?' if total is None else total} messages, {pace} (Ctrl-C stops)",
              file=sys.stderr, flush=True)
    t0 = time.monotonic()
    sent = replay(settings, args.file, speed=speed, step=sys.stdin if args.step else None, report=sys.stdout,
                  progress=sys.stderr)
    of = "" if total is None or sent == total else f" ({total} recorded)"
    print(f"protege replay: {sent} messages from {args.file}{of} in {time.monotonic() - t0:.1f} s")
    return 0


def cmd_secure(args: argparse.Namespace) -> int:
    from .secure import acl, init_secure
    from .team import load_team

    team = load_team(args.team_file, args.set or [])
    if args.action == "acl":
        print(json.dumps(acl(team), indent=2))
        return 0
    who = init_secure(team, Path(args.out), hosts=args.host or ("127.0.0.1", "localhost"), force=args.force)
    print(f"protege secure: test CA, router certificate and credentials for {len(who)} identities in {args.out} "
          f"({', '.join(who)}); private keys in {args.out}/private (mode 0600; the directory's .gitignore keeps "
          f"it out of git). Use it with [zenoh] secure = \"{args.out}\" or the files in {args.out}/nodes.")
    return 0


def cmd_learn_self(args: argparse.Namespace) -> int:
    from .learn_self import learn_self_command  # lazy: the agents' code loads only for this command

    return learn_self_command(args)


def cmd_model(args: argparse.Namespace) -> int:
    from .model import model_command

    # the same router model_command picks: kept for main's one-line "no team at ..., found in ..." message
    args.zenoh_settings = client_settings_for(args.router, getattr(args, "zenoh_config", None))
    return model_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="protege", description="A robot team that learns soccer by watching.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("launch", help="run a team: router, sim, vision, robots, each its own process")
    p.add_argument("team_file", help="a team file (TOML), e.g. deploy/teams/soccer.toml")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--run-dir", help="where logs and node configs go (default runs/<team>-<time>)")
    p.add_argument("--zenoh-config", help=f"a zenoh config file for every node (replaces the loopback default; "
                                          f"same as zenoh.config in the team file, or ${CONFIG_ENV})")
    p.add_argument("--only", action="append", metavar="NODE[,NODE]",
                   help="start only these nodes (a field PC: sim,vision-main; a robot's computer: its robot)")
    p.add_argument("--except", dest="exclude", action="append", metavar="NODE[,NODE]",
                   help="start every node but these (they run on other hosts)")
    p.set_defaults(fn=cmd_launch)

    p = sub.add_parser("check", help="validate a team file and list the nodes it would start")
    p.add_argument("team_file", help="a team file (TOML), e.g. deploy/teams/soccer.toml")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    p.set_defaults(fn=cmd_check)

    p = sub.add_parser("router", help="run a zenoh router (for a multi-host team)")
    p.add_argument("--listen", action="append", help="endpoint to listen on, e.g. tcp/127.0.0.1:7500 (repeatable)")
    p.add_argument("--zenoh-config", help="a zenoh config file for the router (replaces the defaults)")
    p.set_defaults(fn=cmd_router)

    p = sub.add_parser("spy", help="print decoded samples, like `ros2 topic echo`")
    p.add_argument("keyexpr", nargs="?", help="key expression (default: every key of the team but camera frames)")
    _add_team_arg(p)
    p.add_argument("--count", type=int, help="stop after this many samples (default: Ctrl-C)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--camera", action="store_true", help="with no key expression: camera frames too (summarised)")
    p.add_argument("--fields", action="append", metavar="F[,F]", help="show only these fields")
    p.add_argument("--json", action="store_true", help="one JSON object a line: t, key, kind, fields")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_spy)

    p = sub.add_parser("hz", help="print the rate of each key, like `ros2 topic hz` (sim time under a sim clock)")
    p.add_argument("keyexpr", nargs="?", help="key expression (default: every key of the team but camera frames)")
    _add_team_arg(p)
    p.add_argument("--camera", action="store_true", help="with no key expression: camera frames too")
    p.add_argument("--window", type=float, default=1.0, help="s of wall time between reports")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--wall", action="store_true", help="wall-clock rates even under a sim clock")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_hz)

    p = sub.add_parser("nodes", help="list live nodes of a team")
    _add_team_arg(p)
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_nodes)

    p = sub.add_parser("pub", help="publish one message, like `ros2 topic pub` (checked against its kind)")
    p.add_argument("key", help="the zenoh key, e.g. protege/soccer/episode")
    p.add_argument("kind", help="the message kind, e.g. episode_event (protege spy shows each key's kind)")
    p.add_argument("fields", help="its fields as a JSON object (bytes as hex); v and kind are filled in")
    p.add_argument("--count", type=int, default=1, help="publish it this many times")
    p.add_argument("--rate", type=float, default=1.0, help="repeats per second (wall time)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_pub)

    p = sub.add_parser("keys", help="live keys with kind, rate, publishers and subscribers, like `ros2 topic list -t`")
    _add_team_arg(p)
    p.add_argument("--listen", type=float, default=2.0, help="s of wall time to listen (the rates are over this)")
    p.add_argument("--camera", action="store_true", help="pull camera frames too, for their rate (2.7 MB each)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_keys)

    p = sub.add_parser("show", help="a node's state, counters, keys and resolved config, like `ros2 node info`")
    p.add_argument("node", help="the node's name, as `protege nodes` lists it")
    _add_team_arg(p)
    p.add_argument("--listen", type=float, default=2.0, help="s to wait for its heartbeat")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_show)

    p = sub.add_parser("view", help="a live web page of the team on loopback: field, robots, ball, camera, LPs")
    _add_team_arg(p)
    p.add_argument("--port", type=int, default=0, help="HTTP port on 127.0.0.1 (default: any free one, printed)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_view)

    p = sub.add_parser("can-dbc", help="the robots' CAN protocol as a DBC file (cantools, SavvyCAN, analysers)")
    p.add_argument("--node", type=int, action="append", help="CAN node id to cover (repeatable; default all)")
    p.add_argument("--out", "-o", help="write here instead of stdout")
    p.set_defaults(fn=cmd_can_dbc)

    p = sub.add_parser("record", help="record a team's traffic to an MCAP file, like `ros2 bag record`")
    p.add_argument("keyexpr", nargs="?", help="key expression (default: every key of the team but camera frames)")
    _add_team_arg(p)
    p.add_argument("--out", "-o", help="MCAP file (default runs/<team>-<time>.mcap)")
    p.add_argument("--camera", action="store_true", help="camera frames too (2.7 MB each)")
    p.add_argument("--foxglove", action="store_true",
                   help="also write camera images (JPEG) and detected robots and ball in Foxglove's schemas")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_record)

    p = sub.add_parser("replay", help="republish an MCAP recording, like `ros2 bag play`")
    p.add_argument("file", help="an MCAP file written by protege record")
    p.add_argument("--speed", type=float, help="times the recorded pace (default 1; 0 = as fast as possible)")
    p.add_argument("--step", action="store_true",
                   help="paused; each line on stdin advances: Enter = one sim tick, N = N ticks, "
                        "t SEC = up to sim time SEC, c = continue at --speed, q = quit")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_replay)

    p = sub.add_parser("secure", help="TLS + per-node credentials + per-identity ACL for a team (test certificates)")
    p.add_argument("action", choices=("init", "acl"), help="init: make them in --out; acl: print the ACL")
    p.add_argument("team_file", help="a team file (TOML): its nodes get the identities")
    p.add_argument("--out", default="secure", help="directory for the CA, certificates and credentials")
    p.add_argument("--host", action="append", help="a name or address the router is reached at (repeatable)")
    p.add_argument("--force", action="store_true", help="replace existing credentials")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    p.set_defaults(fn=cmd_secure)

    p = sub.add_parser("learn-self", help="self-observation: execute random primitives, train the HMMs")
    p.add_argument("--out", help="model file to write (default: the imitator's model_path)")
    p.add_argument("--executions", type=int, help="usable executions per primitive (default: SelfObservationParams)")
    p.add_argument("--seed", type=int, help="seed (default: SelfObservationParams)")
    p.add_argument("--in-process", action="store_true", help="use the in-process harness instead of a team")
    _add_team_arg(p)
    p.add_argument("--robot", default="imitator", help="the robot that executes the primitives (default imitator)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_learn_self)

    p = sub.add_parser("model", help="print an imitator's repertoire, LPs and accuracies (its model queryable)")
    p.add_argument("--team", default=os.environ.get("PROTEGE_TEAM", "*"), help="team (default: any)")
    p.add_argument("--imitator", default="*", help="imitator robot id (default: any)")
    p.add_argument("--timeout", type=float, default=3.0, help="s to wait for replies")
    p.add_argument("--json", action="store_true", help="one JSON line per imitator instead of the table")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_model)

    # handled before parsing (see main); listed here so `protege --help` shows them
    wants_help = any(a in ("-h", "--help") for a in sys.argv[1:2]) or len(sys.argv) < 2
    for name, (_target, text) in sorted(plugin_commands(with_help=wants_help).items()):
        sub.add_parser(name, add_help=False, help=text)
    sub.add_parser("calibrate", add_help=False,
                   help="calibrate a camera from the field markers; writes a calibration file (--help for more)")
    sub.add_parser("calibrate-intrinsics", add_help=False,
                   help="lens intrinsics from a printed ChArUco/chessboard board, or print one (--help for more)")
    sub.add_parser("vision", add_help=False,
                   help="run a vision server on a camera, file or stream (--help for more)")
    sub.add_parser("check-skill", add_help=False,
                   help="check a custom skill class (module:Class) against seeded situations on every body")
    return parser


#: Subcommands with their own parser (every flag theirs, --help included): name -> "module:function".
_OWN_PARSER = {
    "calibrate": "protege.vision_server.calibration:main",
    "calibrate-intrinsics": "protege.vision_server.intrinsics:main",
    "vision": "protege.console.cli:vision_command",
    "check-skill": "protege.agents.demonstrators.conformance:main",
}
#: Entry-point group of commands other layers and packages add (like ros2cli's): name = "module:function"
#: taking argv; the experiment registers itself here (pyproject.toml), as a third party's command would.
COMMAND_GROUP = "protege.commands"
#: One-line help of a plug-in command: the function's docstring's first line.


def plugin_commands(*, with_help: bool = False) -> dict[str, tuple[str, str]]:
    """Commands registered under :data:`COMMAND_GROUP`: name -> ("module:function", one-line help).

    The help (the function's docstring's first line) is read only `with_help`: it imports the command.
    """
    from importlib.metadata import entry_points

    out: dict[str, tuple[str, str]] = {}
    for ep in entry_points(group=COMMAND_GROUP):
        if ep.name in _OWN_PARSER:
            continue  # a built-in name wins
        text = f"from {ep.value.partition(':')[0]} (--help for more)"
        if with_help:
            try:
                doc = (ep.load().__doc__ or "").strip().splitlines()
                text = f"{doc[0].rstrip('.')} (--help for more)" if doc else text
            except Exception as exc:  # a broken plug-in must not break the built-ins
                text = f"cannot be loaded: {exc}"
        out[ep.name] = (ep.value, text)
    return out


def vision_command(argv: list[str]) -> int:
    """``protege vision``: the vision server's own command, reading ``--team-file`` as the launcher would."""
    from ..vision_server.node import vision_command as serve

    return serve(argv, team_config=team_vision_config)


def team_vision_config(path: str, camera: str | None) -> "VisionConfig":
    """The vision config `protege launch` would give the team's vision server for `camera` (default: the first)."""
    from ..vision_server.node import config_from_dict
    from .team import load_team

    team = load_team(path)
    specs = [sp for sp in team.node_specs() if sp.kind == "vision"]
    if not specs:
        raise ConfigError(path, "the team has no camera")
    names = [sp.name.removeprefix("vision-") for sp in specs]
    cam = camera or names[0]
    if cam not in names:
        raise ConfigError(f"{path}: camera", f"{cam!r} is not a camera of the team", ", ".join(names))
    return config_from_dict(specs[names.index(cam)].config, path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    own = {**{k: v for k, (v, _) in plugin_commands().items()}, **_OWN_PARSER} if argv[:1] else {}
    if argv[:1] and argv[0] in own:  # its own parser takes every flag, --help included
        import importlib

        module, _, fn = own[argv[0]].partition(":")
        return getattr(importlib.import_module(module), fn)(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ConfigError, ZenohConfigError) as exc:
        print(f"protege {args.command}: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError:  # the router is not there: one line, no traceback
        print(f"protege {args.command}: {_no_team(getattr(args, 'zenoh_settings', None))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except OSError as exc:  # a file or directory that is not there or not writable
        print(f"protege {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
