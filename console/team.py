"""Team files: one TOML file describes a whole team run.

A team file names the robots (body, adapter, skill, hat), the clock, the
camera(s), the episodes and the per-component parameters. :func:`load_team`
reads and validates its structure and turns it into the list of nodes the
launcher runs; :func:`check_node_specs` then runs each node's own config loader
(found through the node-kind registry, console/nodekinds.py) on exactly what
the node will be handed, so a typo anywhere is caught before anything starts.
Every error names the team-file field, the bad value and what is allowed, e.g.::

    robots.tank.adapter: 'sim-irr' is not a known adapter (allowed: serial-ir, sim-can, sim-ir, socketcan)
    sim.reset_pausee: unknown field (allowed: ..., reset_pause, ...); did you mean reset_pause = 1?

Swapping a robot from the simulated IR link to CAN is one line:
``adapter = "sim-can"``.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..hardware.profiles import profile
from ..hardware.roster import RobotEntry, parse_robots
from ..runtime.clock import ClockParams, clock_params
from ..runtime.config import ConfigError, apply_override, build_params, parse_override, params_to_dict
from ..runtime.geometry import DEFAULT_FIELD, CameraSpec, FieldSpec, parse_cameras
from ..runtime.keys import check_chunk
from ..runtime.zconfig import DEFAULT_PORT
from .nodekinds import check_module, check_node_config, node_kind



@dataclass(frozen=True)
class RestartPolicy:
    """What the launcher does when a node fails or hangs (docs/protocol.md, "The launcher")."""

    restart: Literal["never", "on-failure"] = "on-failure"
    max_restarts: int = 3  # restarts allowed before the node counts as failed ...
    required: bool = True  # a required node that fails for good stops the team with a non-zero exit
    stable_period: float = 60.0  # ... s of running without a failure after which its restart count is back to 0
    hang_timeout: float = 60.0  # s without a heartbeat while the process lives: hung, killed, restarted (0 = never)


@dataclass(frozen=True)
class NodeEntry:
    """A [nodes.<name>] table: a restart policy for a built-in node, or an extra node of the user's."""

    restart: Literal["never", "on-failure"] = RestartPolicy.restart
    max_restarts: int = RestartPolicy.max_restarts
    required: bool = RestartPolicy.required
    stable_period: float = RestartPolicy.stable_period
    hang_timeout: float = RestartPolicy.hang_timeout
    module: str | None = None  # extra node: run as `python -m <module> --config <file>` (its config is not checked)
    kind: str | None = None  # extra node of a registered kind (console/nodekinds.py): module and config check from it
    config: dict[str, Any] = field(default_factory=dict)  # extra node: its config (team and node are added)
    lockstep: bool = False  # extra node: the clock master waits for its acks
    main: bool = False  # this node ending cleanly ends the run (then it, not the sim, is the main node)

    def policy(self) -> RestartPolicy:
        return RestartPolicy(self.restart, self.max_restarts, self.required, self.stable_period, self.hang_timeout)


@dataclass(frozen=True)
class ZenohSection:
    router: str = "embedded"  # "embedded" (the launcher starts one on loopback) or an endpoint "tcp/host:port"
    port: int = DEFAULT_PORT  # port of the embedded router on 127.0.0.1; 0 = any free port
    config: str | None = None  # a zenoh config file for every node (multi-host); replaces the defaults
    secure: str | None = None  # a `protege secure init` directory: TLS, per-node credentials, per-identity ACL


@dataclass(frozen=True)
class EpisodeParams:
    count: int = 3  # episodes to run before the sim ends the team run (0 = run until stopped)
    time_limit: float = 60.0  # s of sim time before an episode times out
    seed: int = 1  # seed of the first episode's start poses; episode i uses seed + i


@dataclass(frozen=True)
class TeamRobot(RobotEntry):
    """A [robots.<id>] table of a team file: the robot's roster entry and the launcher's restart policy for it."""

    restart: RestartPolicy = RestartPolicy()


@dataclass
class NodeSpec:
    """One process the launcher runs."""

    name: str
    module: str  # run as `python -m <module> --config <file>`
    config: dict[str, Any]
    policy: RestartPolicy = RestartPolicy()
    lockstep: bool = False  # the clock master waits for this node's acks
    main: bool = False  # when this node exits cleanly, the run is over
    kind: str = ""  # registered node kind whose loader checks `config`; "" = unchecked (an extra node's module)
    origins: tuple[tuple[str, str], ...] = ()  # config prefix -> team-file prefix, for error paths (nodekinds.team_path)


@dataclass
class Team:
    name: str
    source: Path | None
    zenoh: ZenohSection
    clock: ClockParams
    episodes: EpisodeParams
    cameras: dict[str, CameraSpec]
    robots: dict[str, TeamRobot]
    sections: dict[str, dict[str, Any]]  # raw [sim], [vision], [imitator] tables for their components
    nodes: dict[str, NodeEntry]  # per-node restart policy overrides and extra nodes
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    field_spec: FieldSpec = DEFAULT_FIELD  # the [field] table: handed to every node (sim, vision, robots, extras)

    def node_specs(self) -> list[NodeSpec]:
        return _node_specs(self)

    def check(self) -> list[ConfigError]:
        """Every problem the nodes' own config loaders find in what the launcher would hand them (a misspelt
        value with a did-you-mean from the team file's value at the problem's path)."""
        return [problem.with_value_hint(self.raw) for problem in check_node_specs(self.node_specs())]


_TOP_LEVEL = ("team", "field", "zenoh", "clock", "episodes", "camera", "robots", "sim", "vision", "imitator", "nodes")


def parse_team(data: dict[str, Any], source: Path | None = None) -> Team:
    """Validate a team-file mapping (already parsed from TOML) and build a :class:`Team`; an error about a
    misspelt value (``clock.mode = "lockstpe"``) gets a did-you-mean from the value `data` holds there."""
    try:
        return _parse_team(data, source)
    except ConfigError as exc:
        hinted = exc.with_value_hint(data)
        if hinted is exc:
            raise
        raise hinted from None


def _parse_team(data: dict[str, Any], source: Path | None) -> Team:
    unknown = sorted(set(data) - set(_TOP_LEVEL))
    if unknown:
        raise ConfigError(unknown[0], "unknown table or field", ", ".join(_TOP_LEVEL))
    name = data.get("team", "default")
    try:
        check_chunk("team", name)
    except ValueError as exc:
        raise ConfigError("team", str(exc)) from None
    zenoh_section = build_params(ZenohSection, data.get("zenoh"), "zenoh")
    if zenoh_section.router != "embedded" and not zenoh_section.router.startswith(("tcp/", "udp/", "tls/", "quic/")):
        raise ConfigError("zenoh.router", f"{zenoh_section.router!r} is neither 'embedded' nor an endpoint",
                          "'embedded' or 'tcp/<host>:<port>'")
    if zenoh_section.secure is not None and (zenoh_section.config is not None or zenoh_section.router != "embedded"):
        raise ConfigError("zenoh.secure", "a secure team runs its own embedded router and writes every node's config",
                          "drop zenoh.config and keep zenoh.router = 'embedded' (other hosts: the files "
                          "`protege secure init` wrote)")
    if not 0 <= zenoh_section.port <= 65535:
        raise ConfigError("zenoh.port", f"{zenoh_section.port} is not a TCP port", "0..65535 (0 = any free port)")
    clock = clock_params(data.get("clock"))
    episodes = build_params(EpisodeParams, data.get("episodes"), "episodes")

    cameras = parse_cameras(data.get("camera"), "camera")

    robots = parse_robots(data.get("robots"), entry_type=TeamRobot)

    nodes = {}
    for node, table in (data.get("nodes") or {}).items():
        try:
            check_chunk("node", node)
        except ValueError as exc:
            raise ConfigError(f"nodes.{node}", str(exc)) from None
        entry = build_params(NodeEntry, table, f"nodes.{node}")
        if entry.kind is not None:
            if entry.module is not None:
                raise ConfigError(f"nodes.{node}.module", "set kind or module, not both",
                                  "kind = a registered node kind, or module = 'package.module'")
            node_kind(entry.kind, f"nodes.{node}.kind")
        nodes[node] = entry
    sections = {}
    for section in ("sim", "vision", "imitator"):
        table = data.get(section) or {}
        if not isinstance(table, dict):
            raise ConfigError(section, "expected a table")
        sections[section] = table
    if "field" in sections["sim"]:  # its place before every node needed it
        raise ConfigError("sim.field", "the field is a team-level setting now, not the sim's",
                          hint="move this table to a [field] table at the top of the team file: the launcher "
                               "hands it to every node (sim, vision, robots, imitator)")
    field_spec = build_params(FieldSpec, data.get("field"), "field")
    return Team(name, source, zenoh_section, clock, episodes, cameras, robots, sections, nodes, raw=data,
                field_spec=field_spec)


def load_team(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Team:
    """Read, override (``a.b=value``) and validate a team file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "team file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    data = copy.deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text)
        apply_override(data, parts, value)
    return parse_team(data, path)


# ------------------------------------------------------------------ nodes


def _robot_public(entry: TeamRobot) -> dict[str, Any]:
    return {k: v for k, v in params_to_dict(entry).items() if k != "restart"}


#: LEGO-style IR has four channels; robots sharing a room get them in turn.
IR_CHANNELS = 4


def _wire_settings(team: Team) -> dict[str, dict[str, Any]]:
    """Every robot's public entry, with the link settings both ends of a simulated wire must share.

    sim-ir robots get distinct IR channels (in team order, unless set) and the
    room's ``[sim] ir`` link settings, so transmitter and receiver agree.
    """
    robots = {}
    ir_index = 0
    for rid, entry in team.robots.items():
        public = _robot_public(entry)
        if entry.adapter == "sim-ir":
            options = dict(public["adapter_options"])
            options.setdefault("channel", ir_index % IR_CHANNELS)
            if team.sections["sim"].get("ir"):
                options.setdefault("link", team.sections["sim"]["ir"])
            public["adapter_options"] = options
            ir_index += 1
        robots[rid] = public
    return robots


def _vision_config(team: Team, camera: str, lockstep: bool) -> dict[str, Any]:
    """The vision node's config: its camera, every robot's hat (id, height, size from its body), the [vision] table.

    ``[vision]`` fields are the vision node's VisionParams; its sub-tables
    ``[vision.detector]`` and ``[vision.calibration]`` go to the detector and
    the calibration monitor. The vision node's loader checks them (check_node_specs).
    """
    section = dict(team.sections["vision"])
    detector = section.pop("detector", {})
    calibration = section.pop("calibration", {})
    spec = team.cameras[camera]
    lens = {"dist": list(spec.dist)} if spec.dist else {}  # a simulated lens is known to its vision server
    vision = {"camera": camera, "lockstep": lockstep, "hfov_deg": spec.hfov_deg, **lens, **section}
    hats = [{"robot": rid, "hat_id": e.hat, "hat_height": profile(e.body).hat_height,
             "hat_size": profile(e.body).hat_size} for rid, e in team.robots.items()]
    return {"team": team.name, "name": f"vision-{camera}", "hats": hats, "vision": vision,
            "detector": detector, "calibration": calibration, "field": params_to_dict(team.field_spec)}


#: Where the vision node's config fields come from in the team file (its loader reports "vision.<table>.<field>").
_VISION_ORIGINS = (("vision.vision", "vision"), ("vision.detector", "vision.detector"),
                   ("vision.calibration", "vision.calibration"), ("vision.hats", "robots"), ("vision.field", "field"),
                   ("vision", "vision"))
#: The sim's config is the team file's tables under the same names, but for the cameras.
_SIM_ORIGINS = (("cameras", "camera"), ("sim.field", "field"))


def _robot_origins(rid: str) -> tuple[tuple[str, str], ...]:
    """A robot's config is its [robots.<id>] entry plus the team-wide tables it is handed."""
    return (("team", "team"), ("clock", "clock"), ("field", "field"), ("robots", "robots"), ("imitator", "imitator"),
            ("", f"robots.{rid}"))


def _node_specs(team: Team) -> list[NodeSpec]:
    """The processes of a team run, in start order: sim, vision (one per camera), robots."""
    field_table = params_to_dict(team.field_spec)
    # every node gets the team, the clock and the one field (the sim in its [sim] table, where it always read it)
    common = {"team": team.name, "clock": params_to_dict(team.clock), "field": field_table}
    robots = _wire_settings(team)
    roster = {rid: {"hat": entry.hat} for rid, entry in team.robots.items()}
    lockstep = team.clock.mode == "lockstep"
    specs: list[NodeSpec] = []
    for cam in team.cameras:
        specs.append(NodeSpec(
            name=f"vision-{cam}",
            module=node_kind("vision").module,
            config=_vision_config(team, cam, lockstep),
            lockstep=lockstep,
            kind="vision",
            origins=_VISION_ORIGINS,
        ))
    for rid, entry in team.robots.items():
        kind = "imitator" if entry.role == "imitator" else "robot"
        specs.append(NodeSpec(
            name=rid,
            module=node_kind(kind).module,
            # a robot knows its own wire settings and its teammates only as names and hats (what a camera shows)
            config={**common, "node": rid, "robot": rid, **robots[rid], "robots": roster,
                    "imitator": team.sections["imitator"] if entry.role == "imitator" else {}},
            policy=entry.restart,
            lockstep=lockstep,
            kind=kind,
            origins=_robot_origins(rid),
        ))
    sim_common = {k: v for k, v in common.items() if k != "field"}
    sim = NodeSpec(
        name="sim",
        module=node_kind("sim").module,
        config={**sim_common, "node": "sim", "robots": robots,
                "cameras": {c: params_to_dict(s) for c, s in team.cameras.items()},
                "episodes": params_to_dict(team.episodes), "sim": {**team.sections["sim"], "field": field_table},
                "expect_lockstep": [s.name for s in specs if s.lockstep]},
        main=True,
        kind="sim",
        origins=_SIM_ORIGINS,
    )
    specs.insert(0, sim)
    builtin = {s.name: s for s in specs}
    for name, entry in team.nodes.items():
        if name in builtin:
            if entry.module is not None or entry.kind is not None:
                field_name = "module" if entry.module is not None else "kind"
                raise ConfigError(f"nodes.{name}.{field_name}", f"{name} is a built-in node; its {field_name} cannot change")
            builtin[name].policy = entry.policy()
        elif entry.module is None and entry.kind is None:
            raise ConfigError(f"nodes.{name}", "no such node in this team; an extra node needs a module or a kind",
                              ", ".join(builtin) + ", or a new name with module = 'package.module' or kind = '<kind>'")
        else:
            kind = entry.kind or ""
            module = node_kind(kind, f"nodes.{name}.kind").module if kind else entry.module
            assert module is not None
            origins = (("team", "team"), ("clock", "clock"), ("field", "field"), ("node", f"nodes.{name}"),
                       ("", f"nodes.{name}.config"))
            specs.append(NodeSpec(name, module, {**common, "node": name, **entry.config},
                                  entry.policy(), lockstep=entry.lockstep and lockstep, kind=kind, origins=origins))
    mains = {name for name, entry in team.nodes.items() if entry.main}
    if mains:  # an explicit main node replaces the sim as the one whose clean exit ends the run
        for spec in specs:
            spec.main = spec.name in mains
    sim.config["expect_lockstep"] = [s.name for s in specs if s.lockstep]
    sim.config["expect_nodes"] = [s.name for s in specs if s is not sim]
    return specs


def check_node_specs(specs: list[NodeSpec]) -> list[ConfigError]:
    """Every problem in the nodes' configs, each at its team-file path: run each node's own loader on
    exactly the JSON the launcher writes for it; for an extra node given by module, check that it exists.

    Empty when the team can start. The same problem reported by several nodes (a bad [clock] field) is
    reported once.
    """
    problems: dict[str, ConfigError] = {}
    for spec in specs:
        try:
            if spec.kind:
                check_node_config(spec.kind, spec.config, spec.origins)
            else:
                check_module(spec.module, f"nodes.{spec.name}.module")
        except ConfigError as exc:
            problems.setdefault(str(exc), exc)
    return list(problems.values())
