"""A secure team: TLS, one zenoh identity (user/password) per node, and an access-control list per identity.

Why per identity: with one shared login every node may publish anything, so
"only the sim publishes the clock" is a wish. Here the router knows who each
client is (zenoh's usrpwd authentication over TLS) and lets it do only what
its part needs:

* the sim alone publishes ``clock``, ``episode``, ``camera/**`` and ``truth/world``,
  answers ``episode`` queries, and reads every ack, IR and CAN key;
* robot X alone publishes ``robot/X/{ir,can,status}`` (the sim's motor side also
  answers on ``robot/X/can``) and its own command log ``truth/commands/X``, and
  reads only its own CAN key of the wires: robot X can neither drive robot Y
  nor forge Y's command record (the evaluator takes a record's robot from its key);
* vision-<cam> alone publishes ``vision/<cam>/detections`` and poses, reading its camera;
* the imitator X also publishes under ``imitator/X/``;
* every node publishes only its own ``status``, ``ack``, ``alive`` and ``lockstep`` keys;
* every node reads the clock, episodes and vision; only ``evaluator`` (tools,
  benches, tests) reads ``truth/**`` or anything else.

``protege secure init TEAM.toml --out DIR`` makes the test CA, the router's
certificate and one password per identity (private keys under DIR/private,
mode 0600, and a .gitignore that keeps the whole directory out of git). With
``[zenoh] secure = "DIR"`` the launcher writes, per run, the router's config
(TLS, the password dictionary, the ACL of this team) and one client config per
node with that node's own credentials; for hosts of their own, ``init`` also
writes ``router.json5`` and ``nodes/<node>.json5`` (docs/multihost.md).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

from ..runtime.config import ConfigError
from ..runtime.zconfig import DEFAULT_PORT

if TYPE_CHECKING:
    from .team import NodeSpec, Team

#: The identity of tools, benches and tests: reads everything (truth included), publishes nothing.
EVALUATOR = "evaluator"
CREDENTIALS = "credentials.txt"  # zenoh's usrpwd dictionary: one user:password per line
CA, CA_KEY = "ca.pem", "private/ca-key.pem"
ROUTER_CERT, ROUTER_KEY = "router.pem", "private/router-key.pem"


@dataclass(frozen=True)
class SecureParams:
    """How `protege secure init` makes a team's test credentials."""

    days: int = 365  # validity of the test certificates
    curve: str = "prime256v1"  # EC keys: small and fast
    password_bytes: int = 18  # random bytes per password (hex-encoded)


def identities(specs: Iterable["NodeSpec"]) -> dict[str, str]:
    """Identity -> role for a team's nodes (sim, vision, robot, imitator, node), plus the evaluator."""
    out: dict[str, str] = {}
    for spec in specs:
        out[spec.name] = spec.kind or "node"
    out[EVALUATOR] = "evaluator"
    return out


def _openssl(*args: str) -> None:
    if shutil.which("openssl") is None:
        raise ConfigError("secure", "the openssl command is needed to make certificates", "install openssl")
    result = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise ConfigError("secure", f"openssl {args[0]} failed: {result.stderr.strip()[-400:]}")


def init_secure(team: "Team", out: Path, *, hosts: Iterable[str] = ("127.0.0.1", "localhost"),
                force: bool = False, params: SecureParams = SecureParams()) -> dict[str, str]:
    """Make the CA, the router certificate (valid for `hosts`) and one password per identity in `out`;
    returns the identities. Refuses to overwrite existing credentials unless `force`."""
    out = Path(out)
    if (out / CREDENTIALS).exists() and not force:
        raise ConfigError(str(out), "already holds credentials", "use --force to make new ones")
    (out / "private").mkdir(parents=True, exist_ok=True)
    os.chmod(out / "private", 0o700)
    (out / ".gitignore").write_text("# test credentials and private keys: never commit them\n*\n")
    ec = ["-newkey", "ec", "-pkeyopt", f"ec_paramgen_curve:{params.curve}", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", str(out / CA_KEY), "-out", str(out / CA), "-days", str(params.days),
             "-subj", f"/CN=protege {team.name} test CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    csr = out / "private" / "router.csr"
    _openssl("req", *ec, "-keyout", str(out / ROUTER_KEY), "-out", str(csr), "-subj", "/CN=protege-router")
    sans = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() or ":" in h else f"DNS:{h}" for h in hosts)
    ext = out / "private" / "router.ext"
    ext.write_text(f"subjectAltName={sans}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
                   "extendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(out / CA), "-CAkey", str(out / CA_KEY), "-CAcreateserial",
             "-out", str(out / ROUTER_CERT), "-days", str(params.days), "-extfile", str(ext))
    for name in (CA_KEY, ROUTER_KEY):
        os.chmod(out / name, 0o600)
    who = identities(team.node_specs())
    lines = [f"{name}:{secrets.token_hex(params.password_bytes)}" for name in who]
    (out / CREDENTIALS).write_text("\n".join(lines) + "\n")
    os.chmod(out / CREDENTIALS, 0o600)
    host = next(iter(hosts), "127.0.0.1")
    endpoint = f"tls/{host}:{DEFAULT_PORT}"
    write_json5(out / "router.json5", router_config(out, [f"tls/0.0.0.0:{DEFAULT_PORT}"], team))
    for name in who:
        write_json5(out / "nodes" / f"{name}.json5", client_config(out, name, [endpoint]))
        os.chmod(out / "nodes" / f"{name}.json5", 0o600)  # it holds the node's password
    return who


def credentials(secure_dir: Path) -> dict[str, str]:
    """user -> password from the dictionary `init_secure` wrote."""
    path = Path(secure_dir) / CREDENTIALS
    if not path.is_file():
        raise ConfigError("zenoh.secure", f"{path} does not exist", f"run `protege secure init TEAM.toml --out {secure_dir}`")
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            user, password = line.split(":", 1)
            out[user.strip()] = password.strip()
    return out


# ------------------------------------------------------------------ the ACL


def _rule(rule_id: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def acl(team: "Team", specs: list["NodeSpec"] | None = None) -> dict[str, Any]:
    """The access_control block: default deny, one policy per identity (see the module docstring)."""
    specs = specs if specs is not None else team.node_specs()
    p = f"protege/{team.name}"
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []

    def grant(who: str, tag: str, *, put: Iterable[str] = (), read: Iterable[str] = (), serve: Iterable[str] = (),
              ask: Iterable[str] = (), tokens: Iterable[str] = ()) -> None:
        ids = []
        for suffix, flows, messages, keys in (
                ("put", ["ingress"], ["put", "delete"], list(put)),
                ("subscribe", ["ingress"], ["declare_subscriber"], list(read)),
                ("receive", ["egress"], ["put", "delete"], list(read)),
                ("serve", ["ingress"], ["declare_queryable", "reply"], list(serve)),
                ("answer", ["egress"], ["query"], list(serve)),
                ("ask", ["ingress"], ["query"], list(ask)),
                ("answers", ["egress"], ["reply"], list(ask)),
                ("token", ["ingress"], ["liveliness_token"], list(tokens))):
            if keys:
                rule_id = f"{who}-{tag}-{suffix}"
                rules.append(_rule(rule_id, flows, messages, keys))
                ids.append(rule_id)
        policies.append({"id": f"{who}-{tag}", "rules": ids, "subjects": [who]})

    everyone = list(identities(specs))
    # what every identity may do: see who is interested (so its publishers are not filtered out), see
    # presence, ask for presence, hold its own tokens, publish its own heartbeat and acks, read the
    # clock, episodes and vision, and ask for the running episode
    rules.append(_rule("interest", ["egress"], ["declare_subscriber", "declare_queryable"], [f"{p}/**"]))
    rules.append(_rule("presence", ["ingress"], ["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/**"]))
    rules.append(_rule("presence-seen", ["egress"], ["liveliness_token"], [f"{p}/**"]))
    policies.append({"id": "everyone", "rules": ["interest", "presence", "presence-seen"],
                     "subjects": everyone})
    for name in everyone:
        subjects.append({"id": name, "usernames": [name]})
        if name == EVALUATOR:
            grant(name, "reads", read=[f"{p}/**"], ask=[f"{p}/**"])
            continue
        grant(name, "own", put=[f"{p}/status/{name}", f"{p}/ack/{name}"],
              tokens=[f"{p}/alive/{name}", f"{p}/lockstep/{name}"],
              read=[f"{p}/clock", f"{p}/episode", f"{p}/vision/**", f"{p}/robot/*/pose"], ask=[f"{p}/episode"])
    for spec in specs:
        n, kind = spec.name, spec.kind
        if kind == "sim":
            grant(n, "sim", put=[f"{p}/clock", f"{p}/episode", f"{p}/camera/**", f"{p}/truth/world",
                                 f"{p}/robot/*/can"],
                  read=[f"{p}/ack/*", f"{p}/robot/*/ir", f"{p}/robot/*/can"], serve=[f"{p}/episode"])
        elif kind == "vision":
            cam = n.split("-", 1)[1] if "-" in n else n
            grant(n, "vision", put=[f"{p}/vision/{cam}/detections", f"{p}/robot/*/pose"],
                  read=[f"{p}/camera/{cam}/frame"])
        elif kind in ("robot", "imitator"):
            robot = spec.config.get("robot", n)
            put = [f"{p}/robot/{robot}/ir", f"{p}/robot/{robot}/can", f"{p}/robot/{robot}/status"]
            if kind == "robot":  # its own command log only: robot X cannot forge robot Y's record
                put.append(f"{p}/truth/commands/{robot}")
            serve: list[str] = []
            if kind == "imitator":
                put.append(f"{p}/imitator/{robot}/**")
                serve.append(f"{p}/imitator/{robot}/**")
            grant(n, kind, put=put, read=[f"{p}/robot/{robot}/can"], serve=serve)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ------------------------------------------------------------------ configs


def router_config(secure_dir: Path, listen: list[str], team: "Team", specs: list["NodeSpec"] | None = None
                  ) -> dict[str, Any]:
    d = Path(secure_dir).resolve()
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"listen_certificate": str(d / ROUTER_CERT), "listen_private_key": str(d / ROUTER_KEY)}},
            "auth": {"usrpwd": {"dictionary_file": str(d / CREDENTIALS)}},
        },
        "access_control": acl(team, specs),
    }


def client_config(secure_dir: Path, identity: str, connect: list[str], password: str | None = None
                  ) -> dict[str, Any]:
    d = Path(secure_dir).resolve()
    if password is None:
        password = credentials(d).get(identity)
        if password is None:
            raise ConfigError("zenoh.secure", f"{d / CREDENTIALS} has no credentials for {identity!r}",
                              "run `protege secure init` again for this team (--force)")
    return {
        "mode": "client",
        "connect": {"endpoints": connect, "timeout_ms": 5000, "exit_on_failure": True},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {"root_ca_certificate": str(d / CA)}},
                      "auth": {"usrpwd": {"user": identity, "password": password}}},
    }


def write_json5(path: Path, config: dict[str, Any]) -> Path:
    """JSON is JSON5: one file zenoh reads with zenoh.Config.from_file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("// written by protege (console/secure.py); do not edit: regenerate it\n"
                    + json.dumps(config, indent=2) + "\n")
    return path


def run_configs(secure_dir: Path, out: Path, team: "Team", specs: list["NodeSpec"], endpoint: str
                ) -> dict[str, Path]:
    """What the launcher writes for one run: ``router`` and one client config per identity (mode 0600)."""
    paths = {"router": write_json5(out / "router.json5", router_config(secure_dir, [endpoint], team, specs))}
    passwords = credentials(secure_dir)
    for name in identities(specs):
        if name not in passwords:
            raise ConfigError("zenoh.secure", f"{Path(secure_dir) / CREDENTIALS} has no credentials for {name!r}",
                              "run `protege secure init` again for this team (--force)")
        paths[name] = write_json5(out / f"{name}.json5",
                                  client_config(secure_dir, name, [endpoint], passwords[name]))
        os.chmod(paths[name], 0o600)
    return paths
