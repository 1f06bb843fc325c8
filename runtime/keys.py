"""The key space, in one place.

Every key lives under ``<root>/<team>`` (default root ``protege``). Node and
robot ids are single key chunks: lowercase letters, digits, ``_`` and ``-``.
docs/protocol.md documents each key and its message; keep the two in step.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_ROOT = "protege"
_CHUNK = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")


class KeyNameError(ValueError):
    """A name that cannot be used as a key chunk."""


def check_chunk(kind: str, name: str) -> str:
    """Validate one key chunk (a team, node, robot or camera name)."""
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise KeyNameError(
            f"{kind} name {name!r} cannot be used in a zenoh key: use lowercase letters, digits, '_' or '-', "
            "starting with a letter or digit"
        )
    return name


@dataclass(frozen=True)
class Keys:
    """Builds every key of one team."""

    team: str = "default"
    root: str = DEFAULT_ROOT

    def __post_init__(self) -> None:
        check_chunk("team", self.team)
        check_chunk("root", self.root)

    @property
    def prefix(self) -> str:
        return f"{self.root}/{self.team}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    # time and lockstep
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def ack(self, node: str) -> str:
        return f"{self.prefix}/ack/{check_chunk('node', node)}"

    def acks(self) -> str:
        return f"{self.prefix}/ack/*"

    def lockstep(self, node: str) -> str:
        """Liveliness token of a lockstep member: the clock master waits for every such node."""
        return f"{self.prefix}/lockstep/{check_chunk('node', node)}"

    def all_lockstep(self) -> str:
        return f"{self.prefix}/lockstep/*"

    # camera and vision
    def camera_frame(self, camera: str) -> str:
        return f"{self.prefix}/camera/{check_chunk('camera', camera)}/frame"

    def camera_frames(self) -> str:
        return f"{self.prefix}/camera/*/frame"

    def camera_calibration(self, camera: str) -> str:
        return f"{self.prefix}/camera/{check_chunk('camera', camera)}/calibration"

    def detections(self, camera: str) -> str:
        return f"{self.prefix}/vision/{check_chunk('camera', camera)}/detections"

    def all_detections(self) -> str:
        return f"{self.prefix}/vision/*/detections"

    def pose(self, robot: str) -> str:
        return f"{self.prefix}/robot/{check_chunk('robot', robot)}/pose"

    def poses(self) -> str:
        return f"{self.prefix}/robot/*/pose"

    # robot links (simulated hardware wire traffic)
    def can(self, robot: str) -> str:
        return f"{self.prefix}/robot/{check_chunk('robot', robot)}/can"

    def ir(self, robot: str) -> str:
        return f"{self.prefix}/robot/{check_chunk('robot', robot)}/ir"

    def robot_status(self, robot: str) -> str:
        return f"{self.prefix}/robot/{check_chunk('robot', robot)}/status"

    # imitator outputs
    def prediction(self, imitator: str) -> str:
        return f"{self.prefix}/imitator/{check_chunk('imitator', imitator)}/prediction"

    def recognized(self, imitator: str) -> str:
        return f"{self.prefix}/imitator/{check_chunk('imitator', imitator)}/recognized"

    def decision(self, imitator: str) -> str:
        return f"{self.prefix}/imitator/{check_chunk('imitator', imitator)}/decision"

    def lp(self, imitator: str) -> str:
        return f"{self.prefix}/imitator/{check_chunk('imitator', imitator)}/lp"

    def model(self, imitator: str) -> str:
        return f"{self.prefix}/imitator/{check_chunk('imitator', imitator)}/model"

    # episodes, ground truth, presence
    def episode(self) -> str:
        return f"{self.prefix}/episode"

    def truth(self, what: str = "world") -> str:
        return f"{self.prefix}/truth/{check_chunk('truth', what)}"

    def commands(self, robot: str) -> str:
        """A robot's own command log (evaluator only): a key per robot, so the secure ACL lets each write only its own."""
        return f"{self.prefix}/truth/commands/{check_chunk('robot', robot)}"

    def all_commands(self) -> str:
        return f"{self.prefix}/truth/commands/*"

    def all_truth(self) -> str:
        return f"{self.prefix}/truth/**"

    def alive(self, node: str) -> str:
        return f"{self.prefix}/alive/{check_chunk('node', node)}"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*"

    def status(self, node: str) -> str:
        return f"{self.prefix}/status/{check_chunk('node', node)}"

    def all_status(self) -> str:
        return f"{self.prefix}/status/*"

    def node_of(self, key: str) -> str:
        """The last chunk of a per-node key such as alive/<node> or ack/<node>."""
        return key.rsplit("/", 1)[-1]


#: A key that carries no message: a liveliness token (presence), declared, never put.
LIVELINESS = "liveliness token"

#: What each key of a team carries, as docs/protocol.md's key table says (tests/test_keys_config.py holds the
#: two together): the key below ``<root>/<team>/``, one ``*`` per name chunk, and its message kind (or
#: LIVELINESS). ``imitator/*/model`` is a queryable whose replies are ``imitator_model`` messages.
KEY_KINDS: tuple[tuple[str, str], ...] = (
    ("clock", "clock"),
    ("ack/*", "ack"),
    ("lockstep/*", LIVELINESS),
    ("camera/*/frame", "camera_frame"),
    ("camera/*/calibration", "camera_calibration"),
    ("vision/*/detections", "detection_frame"),
    ("robot/*/pose", "robot_pose"),
    ("robot/*/ir", "ir_packet"),
    ("robot/*/can", "can_frame"),
    ("robot/*/status", "robot_status"),
    ("imitator/*/recognized", "recognized"),
    ("imitator/*/prediction", "prediction"),
    ("imitator/*/lp", "learning_preference"),
    ("imitator/*/decision", "decision"),
    ("imitator/*/model", "imitator_model"),
    ("episode", "episode_event"),
    ("truth/world", "truth"),
    ("truth/episode", "episode_truth"),
    ("truth/commands/*", "command_record"),
    ("alive/*", LIVELINESS),
    ("status/*", "node_status"),
)


def key_kind(key: str) -> tuple[str, str] | None:
    """(pattern, kind) the protocol gives a full key ``<root>/<team>/...`` (see KEY_KINDS); None for a key it
    does not know (another root's layout, a key of the user's, a mistyped one), so a tool can say so."""
    chunks = key.strip("/").split("/")
    if len(chunks) < 3:
        return None
    rest = chunks[2:]
    for pattern, kind in KEY_KINDS:
        parts = pattern.split("/")
        if len(parts) == len(rest) and all(p == "*" and _CHUNK.match(c) or p == c for p, c in zip(parts, rest)):
            return pattern, kind
    return None
