"""The `controller` node as a separate process, without a vehicle: it must hold the brake and
say why, at its rate, until it has a trajectory, an OPM and fresh state."""
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from opm_control import topics
from opm_control.ros.convert import COMMAND_JOINTS

pytestmark = pytest.mark.ros


def test_holds_the_brake_without_inputs(procs, client):
    node = procs.node("controller")
    lock = threading.Lock()
    cmds, diags = [], []

    def on_cmd(m):
        with lock:
            cmds.append((time.monotonic(), m))

    def on_diag(m):
        with lock:
            diags.extend(s for s in m.status if s.name.startswith("controller"))

    client.node.create_subscription(JointState, topics.CONTROL_COMMAND, on_cmd, 10)
    client.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, 10)
    client.wait_for(lambda: len(cmds) > 60 and diags, timeout=30, what="commands and diagnostics")
    with lock:
        window = cmds[-50:]
        status = diags[-1]
    rate = (len(window) - 1) / (window[-1][0] - window[0][0])
    assert 35.0 < rate < 65.0, rate                       # 50 Hz, loosely (shared machine)
    for _, msg in window:
        values = dict(zip(msg.name, msg.position))
        assert set(COMMAND_JOINTS) <= set(values)
        assert values["throttle"] == 0.0 and values["brake"] > 0.0
    kv = {v.key: v.value for v in status.values}
    # no trajectory, no state: idle, or stopped with the stale input named
    assert kv["trajectories"] == "0"
    assert kv["mode"] == "idle" or (kv["mode"] == "stopped" and "stale" in kv["stop_reason"]), kv
    assert node.alive()
