"""The ``protege`` command line.

Subcommands: launch, check, router, spy, hz, nodes, keys, show, pub, record, replay, view, foxglove, secure,
learn-self, model, experiment, calibrate, calibrate-intrinsics, vision.
Tools that talk to a running team find it by the one rule every protege client follows
(:mod:`protege.runtime.zconfig`): the router from ``--router``, else a zenoh config file
(``--zenoh-config`` / ``ZENOH_CONFIG``), else ``PROTEGE_ROUTER``, else the run folder's ``endpoint``
(``$PROTEGE_RUN``, else ``runs/latest``, written by the launcher); the team from ``--team``, else
``PROTEGE_TEAM``, else the run folder's ``team``. They print what they took; with no router anywhere,
or one that is not there, they say so in one line and exit 1.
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
from ..runtime.zconfig import (ANY_TEAM, CONFIG_ENV, LATEST_RUN, NoTeamError, TeamChoice, ZenohConfigError, ZenohSettings,
                               client_settings_for, find_team)
from .tools import KeyExprError, resolve_keyexpr

if TYPE_CHECKING:
    from ..vision_server.pipeline import VisionConfig
    from .team import Team


def _settings(args: argparse.Namespace) -> ZenohSettings:
    """The tool's zenoh settings (a tool's: it fails at once when its router is not there), said on stderr
    with the team it works on."""
    settings = client_settings_for(args.router, getattr(args, "zenoh_config", None), fail_fast=True)
    args.zenoh_settings = settings  # for the one-line "no team" message in main
    team = f"; {_team(args).describe()}" if hasattr(args, "team") else ""
    print(f"protege {args.command}: connecting to {settings.where()}{team}", file=sys.stderr, flush=True)
    return settings


def _team(args: argparse.Namespace) -> TeamChoice:
    """The team the tool works on (find_team's rule), decided once per command."""
    if getattr(args, "team_choice", None) is None:
        args.team_choice = find_team(args.team)
    return args.team_choice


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
    ended = choice.run.ended() if choice.run is not None else ""
    return f"no team at {where}, {choice.found()}{f' (that run ended: {ended})' if ended else ''}: is it running?"


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--router", help="router endpoint, e.g. tcp/127.0.0.1:7447 (default: the run folder's)")
    p.add_argument("--zenoh-config", help=f"a zenoh config file (replaces the defaults; also ${CONFIG_ENV})")


def _add_team_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--team", help="the team's name, its keys' second chunk (default $PROTEGE_TEAM, else the run "
                                  "folder's team file, else every team on the router)")


def _team_prefix(args: argparse.Namespace) -> str:
    return _team(args).prefix


def _keyexpr(args: argparse.Namespace, camera: bool = False) -> str | list[str]:
    """The command's key expression, relative ones under the team (``robot/*/pose``), or by default every key
    of the team (camera frames only with `camera`)."""
    from .tools import team_keyexprs

    if args.keyexpr:
        return resolve_keyexpr(args.keyexpr, _team(args))
    return team_keyexprs(_team_prefix(args), camera=camera)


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
                            only=_names(args.only), exclude=_names(args.exclude), latest=LATEST_RUN)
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
    from .tools import spy

    keyexpr = _keyexpr(args, camera=args.camera)
    fields = [f for v in args.fields or [] for f in v.split(",") if f] or None
    try:
        spy(_settings(args), keyexpr, count=args.count, duration=args.duration, fields=fields, as_json=args.json)
    except KeyboardInterrupt:
        pass
    return 0


def cmd_hz(args: argparse.Namespace) -> int:
    from .tools import hz

    keyexpr = _keyexpr(args, camera=args.camera)
    try:
        hz(_settings(args), keyexpr, window=args.window, duration=args.duration, wall=args.wall)
    except KeyboardInterrupt:
        pass
    return 0


def cmd_nodes(args: argparse.Namespace) -> int:
    from .tools import nodes

    settings = _settings(args)
    table = nodes(settings, _team_prefix(args))
    return 0 if table else 1


def cmd_pub(args: argparse.Namespace) -> int:
    from .tools import PubError, build_message, check_bounds, check_key, kind_type, pub

    try:  # the kind, then whether the key carries it, then the fields, then what every node would refuse
        kind_type(args.kind)
        key = resolve_keyexpr(args.key, _team(args))
        if _team(args).name == ANY_TEAM and key != args.key and not args.key.startswith("/"):
            raise PubError(f"{args.key!r} is relative to the team, and no team is known: give --team or a full key")
        note = check_key(key, args.kind)
        message = build_message(args.kind, args.fields)
        check_bounds(message, _run_field())
    except PubError as exc:
        print(f"protege pub: {exc}", file=sys.stderr)
        return 2
    if note:
        print(f"protege pub: {note}", file=sys.stderr)
    sent = pub(_settings(args), key, message, count=args.count, rate=args.rate)
    print(f"protege pub: {sent} x {message.KIND} on {key}", file=sys.stderr)
    return 0


def _run_field():
    """The field of the team the run folder describes (its nodes' configs), or None when unknown."""
    from ..runtime.zconfig import find_run
    from .tools import run_field

    run = find_run()
    return None if run is None else run_field(run.path)


def cmd_keys(args: argparse.Namespace) -> int:
    from .tools import keys

    settings = _settings(args)
    table = keys(settings, _team_prefix(args), listen=args.listen, camera=args.camera)
    return 0 if table else 1


def cmd_show(args: argparse.Namespace) -> int:
    from .tools import show

    settings = _settings(args)
    run = _run_of(settings)
    info = show(settings, _team_prefix(args), args.node, listen=args.listen,
                config_dir=str(run / "config") if run is not None else None)
    return 0 if info else 1


def cmd_view(args: argparse.Namespace) -> int:
    from .view import ViewParams, serve

    settings = _settings(args)
    serve(settings, _team_prefix(args), params=ViewParams(port=args.port), run=_run_of(settings))
    return 0


def _run_of(settings: ZenohSettings) -> "Path | None":
    """The run folder of the team `settings` reach, when they were found through one (its journal, configs)."""
    from ..runtime.zconfig import find_run

    if settings.router is not None and settings.router.run is not None:
        return settings.router.run.path
    run = find_run()  # an explicit router or config file: the run folder, when it names the same router
    if run is not None and (settings.config_file or run.endpoint in settings.connect):
        return run.path
    return None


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
    from .record import camera_options, record

    try:
        camera_options(args.camera, args.jpeg_quality, args.jpeg_scale)
    except ValueError as exc:
        print(f"protege record: {exc}", file=sys.stderr)
        return 2
    keyexpr = _keyexpr(args, camera=args.camera is not None) if args.keyexpr else None
    team = _team(args)
    name = "all" if team.name == ANY_TEAM else team.name
    out = Path(args.out or f"runs/{name}-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    settings = _settings(args)
    quality, scale = camera_options(args.camera, args.jpeg_quality, args.jpeg_scale)
    camera = "no camera frames (--camera jpeg or raw records them)" if args.camera is None else \
        f"camera frames as {args.camera} (images: JPEG quality {quality}, {scale:g} of the frame's size)"
    print(f"protege record: to {out}, {camera} (Ctrl-C stops)", file=sys.stderr, flush=True)
    stats = record(settings, out, keyexpr, team=team.name, camera=args.camera, count=args.count,
                   duration=args.duration, progress=sys.stderr, run=_run_of(settings),
                   jpeg_quality=args.jpeg_quality, image_scale=args.jpeg_scale)
    print(f"protege record: {stats.summary()}")
    return 0 if stats.messages else 1


def cmd_foxglove(args: argparse.Namespace) -> int:
    from .foxglove import FoxgloveMissing, FoxgloveParams, layout_text, serve, snapshot

    if args.layout:
        text = layout_text(args.layout)
        if args.out:
            Path(args.out).write_text(text)
            print(f"protege foxglove: layout for {args.layout} in {args.out} (Foxglove: Layouts -> Import)",
                  file=sys.stderr)
        else:
            sys.stdout.write(text)
        return 0
    if args.snapshot:
        if not args.out:
            print("protege foxglove: --snapshot needs -o PNG", file=sys.stderr)
            return 2
        try:
            out = snapshot(args.snapshot, args.out, until=args.at)
        except ValueError as exc:
            print(f"protege foxglove: {exc}", file=sys.stderr)
            return 1
        print(f"protege foxglove: {args.snapshot}'s scene in {out}", file=sys.stderr)
        return 0
    params = FoxgloveParams()
    host = args.host or params.host
    if host != params.host:
        print(f"protege foxglove: listening on {host}, not loopback: whoever reaches it sees the team's traffic",
              file=sys.stderr)
    settings = _settings(args)
    run = _run_of(settings)
    from .tools import run_field

    try:
        serve(settings, _team_prefix(args), run_dir=run, field=run_field(run) if run else None, params=params,
              host=host, port=args.port, camera=not args.no_camera)
    except FoxgloveMissing as exc:
        print(f"protege foxglove: {exc}", file=sys.stderr)
        return 2
    return 0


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
    args.zenoh_settings = client_settings_for(args.router, getattr(args, "zenoh_config", None), fail_fast=True)
    return model_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="protege", description="A robot team that learns soccer by watching.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("launch", help="run a team: router, sim, vision, robots, each its own process")
    p.add_argument("team_file", help="a team file (TOML), e.g. deploy/teams/soccer.toml")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--run-dir", help="where logs and node configs go (default runs/<team>-<time>); runs/latest "
                                     "points at it either way, so the tools started here find the team")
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
    p.add_argument("keyexpr", nargs="?", help="key expression, under the team unless it starts with protege/ "
                                              "(robot/*/pose); default: every key of the team but camera frames")
    _add_team_arg(p)
    p.add_argument("--count", type=int, help="stop after this many samples (default: Ctrl-C)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--camera", action="store_true", help="with no key expression: camera frames too (summarised)")
    p.add_argument("--fields", action="append", metavar="F[,F]", help="show only these fields")
    p.add_argument("--json", action="store_true", help="one JSON object a line: t, key, kind, fields")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_spy)

    p = sub.add_parser("hz", help="print the rate of each key, like `ros2 topic hz` (sim time under a sim clock)")
    p.add_argument("keyexpr", nargs="?", help="key expression, under the team unless it starts with protege/ "
                                              "(robot/*/pose); default: every key of the team but camera frames")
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
    p.add_argument("key", help="the zenoh key, e.g. episode (under the team) or protege/soccer/episode")
    p.add_argument("kind", help="the message kind, e.g. episode_event (protege spy shows each key's kind)")
    p.add_argument("fields", help="its fields as a JSON object (bytes as hex); v and kind are filled in")
    p.add_argument("--count", type=int, default=1, help="publish it this many times")
    p.add_argument("--rate", type=float, default=1.0, help="repeats per second (wall time)")
    _add_team_arg(p)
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
    p.add_argument("keyexpr", nargs="?", help="key expression, under the team unless it starts with protege/ "
                                              "(robot/*/pose); default: every key of the team but camera frames")
    _add_team_arg(p)
    p.add_argument("--out", "-o", help="MCAP file (default runs/<team>-<time>.mcap)")
    p.add_argument("--camera", nargs="?", const="jpeg", choices=("jpeg", "raw"),
                   help="camera frames too: jpeg (a bare --camera) keeps each only as a Foxglove CompressedImage "
                        "(JPEG, quality 80, half size: ~22 MB per minute of 30 Hz frames); raw also keeps the frames "
                        "as sent (2.7 MB each, ~3.4 GB a minute) for replaying into a vision server")
    p.add_argument("--jpeg-quality", type=int, help="with --camera: the images' JPEG quality, 1-100 (default 80)")
    p.add_argument("--jpeg-scale", type=float,
                   help="with --camera: the images' size as a fraction of the frames' (default 0.5; 1 = full size, "
                        "about 3.5x the bytes)")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_record)

    p = sub.add_parser("foxglove", help="serve the running team to Foxglove over its WebSocket protocol (loopback); "
                                        "or write a layout (--layout) or a picture of a recording (--snapshot)")
    _add_team_arg(p)
    p.add_argument("--port", type=int, help="WebSocket port (default FoxgloveParams.port, Foxglove's 8765; "
                                            "0 = any free one, printed)")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1: loopback only)")
    p.add_argument("--no-camera", action="store_true", help="do not subscribe to camera frames at all")
    p.add_argument("--layout", metavar="TEAM_FILE",
                   help="instead: write a Foxglove layout for this team file (scene, camera, LPs, poses)")
    p.add_argument("--snapshot", metavar="RECORDING",
                   help="instead: draw the recording's scene (as Foxglove's 3D panel from above) and its camera "
                        "image into -o PNG (matplotlib)")
    p.add_argument("--at", type=float, help="with --snapshot: the scene at this sim time (default: the last)")
    p.add_argument("--out", "-o", help="with --layout (default stdout) or --snapshot: the file to write")
    _add_zenoh_args(p)
    p.set_defaults(fn=cmd_foxglove)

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
    _add_team_arg(p)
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

    try:
        return serve(argv, team_config=team_vision_config)
    except NoTeamError as exc:  # next to a team that is not there: the tools' one line, not a traceback
        print(f"protege vision: {exc} (or run it with --own-router)", file=sys.stderr)
        return 1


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
    except NoTeamError as exc:  # nowhere to look: one line, exit 1 like a router that is not there
        print(f"protege {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyExprError as exc:
        print(f"protege {args.command}: {exc}", file=sys.stderr)
        return 2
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
