"""agents.imitator: the robot that learns by watching.

brain.py is its core (a :class:`~protege.runtime.brain.Brain`); its parts, self-observation (self_observe.py),
learning (learning.py) and acting (acting.py), never import the brain: they get what they need of it through
the small :class:`~.host.Host` interface (host.py). store.py saves and resumes what it learned, learn_self.py
learns its self-model in one process, node.py is its process. May import the rest of agents/ and the floors
below; never console/ or experiment/.
"""
