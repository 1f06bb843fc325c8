"""Learning: recognised primitives -> behaviours, forward models, learning preference, candidate buffer.

A pure library (no zenoh, no files, no clock): the imitator's brain (in its node or in the in-process runner) feeds a
:class:`Learner` the pieces the segmenter recognised in every demonstrator's stream and the referee's
events, and read back items seen (for acting), predictions, LPs and the main repertoire.
docs/learning.md explains the mechanisms.
"""

from .forward_model import MAIN, ForwardModel, ItemStats
from .items import GAP, IDLE, Behaviour, Change, PrimitiveEffect, behaviour_name, change_distance, compose, \
    compose_all
from .learner import REFEREE_EVENTS, STATE_VERSION, ItemSeen, Learner, Piece
from .params import LearningParams
from .situation import Outcome, Situation, outcome, usefulness

__all__ = [
    "MAIN", "ForwardModel", "ItemStats", "GAP", "IDLE", "Behaviour", "Change", "PrimitiveEffect", "behaviour_name",
    "change_distance", "compose", "compose_all", "REFEREE_EVENTS", "STATE_VERSION", "ItemSeen", "Learner", "Piece",
    "LearningParams", "Outcome", "Situation", "outcome", "usefulness",
]
