"""agents: every robot's brain (floor 4).

demonstrators/ (the skills), recognition/ (features, VQ, HMMs, online segmentation, self-observation),
learning/ (forward models, behaviours, learning preference), acting/ (the learned repertoire and the policy),
imitator/ (the imitator: brain, parts, node), robot_node.py (a demonstrator's node), nodeconfig.py (the config
fields both robot nodes share) and worldview.py (what a robot knows from vision). May import runtime/,
hardware/, vision_server/ and sim/; never console/ or experiment/.
"""
