"""console: the operator's layer (floor 5).

The launcher (the self-model a launch needs first, selfmodel.py), the `protege` CLI, team files and node kinds,
the tools (spy, hz, nodes, keys, show, pub), the live view, record/replay, secure (TLS, logins, ACL),
`protege model` and `protege learn-self`. May import every floor below it (runtime/ to agents/); never
experiment/, which adds its command through the ``protege.commands`` entry-point group.
"""
