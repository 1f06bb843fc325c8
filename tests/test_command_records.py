"""Issue #20: a command record's robot is its key's (truth/commands/<robot>), never its payload's.

Under the secure ACL robot X may write only truth/commands/X (tests/test_secure_team.py); here the experiment's
evaluator, on an open router, keeps a record that names its own key's robot and refuses one that names another.
"""

from __future__ import annotations

import pytest

from protege.experiment.parts import Evaluator
from protege.runtime.keys import Keys
from protege.runtime.messages import CommandRecord
from protege.runtime.zconfig import client_settings, open_session

from conftest import wait_until

pytestmark = pytest.mark.integration


def test_the_evaluator_takes_a_command_records_robot_from_its_key(router_endpoint):
    keys = Keys("cmd-records")
    ev = Evaluator(keys.team, "imitator", router_endpoint)
    try:
        with open_session(client_settings(router_endpoint)) as tank:
            pub = tank.declare_publisher(keys.commands("tank"))
            assert wait_until(lambda: pub.matching_status.matching, 10)
            pub.put(CommandRecord("clumsy", "forward", 1.0, 0.3).encode())  # on tank's key, about clumsy
            pub.put(CommandRecord("tank", "forward", 2.0, 0.3).encode())
            assert wait_until(lambda: ev.drain() == [] and ev.bad + len(ev.commands.get("tank", [])) >= 2, 10)
        assert ev.bad == 1 and "clumsy" not in ev.commands
        assert [c.t_start for c in ev.commands["tank"]] == [2.0]
    finally:
        ev.close()
