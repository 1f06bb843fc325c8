"""runtime: the ground floor (floor 0) every protege process stands on.

Messages (every kind, msgpack on the wire), keys, the node lifecycle, the clock and lockstep, config loading,
field and camera geometry, input bounds, model files, zenoh config and the router, the one registry shape
(names that stand for code: adapters, node kinds, skills) and the :class:`Brain` protocol every robot's core
implements (runtime/brain.py). It imports nothing of protege above it, not even inside a function
(tests/test_layers.py).
"""
