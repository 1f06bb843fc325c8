"""sim: the simulated field (floor 3).

The pymunk world and bodies, the camera renderer, the episode schedule and referee, the sim node, the harness
(world, bodies and camera driven directly) and the one in-process runner (sim/runner.py), which drives any
:class:`~protege.runtime.brain.Brain` against the harness through the vision pipeline, with no zenoh. May import
runtime/, hardware/ and vision_server/; nothing above.
"""
