"""The `preference` node as a separate process: changes through the parameter services, refusals
that leave the active OPM alone, the latched topic, and persistence across a restart."""
import math
import threading
from pathlib import Path

import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, String

from opm_control import topics
from opm_control.opm import FIELDS, preset
from opm_control.ros.convert import opm_from_msg
from opm_control.ros.qos import LATCHED

pytestmark = pytest.mark.ros
NODE = "/" + topics.PREFERENCE_NODE
NAMES = ["preset", *FIELDS]


class Watcher:
    """Records every OPM published on /opm/active."""

    def __init__(self, client):
        self.lock = threading.Lock()
        self.received = []
        self.sub = client.node.create_subscription(
            Float64MultiArray, topics.OPM_ACTIVE, self._on, LATCHED)

    def _on(self, msg):
        with self.lock:
            self.received.append(opm_from_msg(msg))

    def last(self):
        with self.lock:
            return self.received[-1] if self.received else None

    def count(self):
        with self.lock:
            return len(self.received)


def set_atomic(client, **values):
    params = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
    res = client.call(SetParametersAtomically, f"{NODE}/set_parameters_atomically",
                      SetParametersAtomically.Request(parameters=params))
    return res.result


def get_values(client):
    res = client.call(GetParameters, f"{NODE}/get_parameters", GetParameters.Request(names=NAMES))
    return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
            for n, v in zip(NAMES, res.values)}


def start(procs, state_file, **params):
    return procs.node("preference", params={"state_file": str(state_file), **params})


def test_change_refuse_latch_restart(procs, client, tmp_path):
    state = tmp_path / "pref.yaml"
    node = start(procs, state)
    watcher = Watcher(client)
    client.wait_for(lambda: watcher.last() is not None, what="the latched default OPM")
    assert watcher.last() == preset("road_test")

    # a valid preset change: accepted, published, parameters follow
    res = set_atomic(client, preset="cautious")
    assert res.successful, res.reason
    client.wait_for(lambda: watcher.last() == preset("cautious"), what="cautious published")
    vals = get_values(client)
    assert vals["preset"] == "cautious" and vals["a_y_max"] == 0.9

    # each kind of invalid change: refused with its reason, nothing changes, nothing published
    published = watcher.count()
    bad = [
        (dict(preset="sporty"), "unknown preset 'sporty'"),
        (dict(preset="custom", a_x_max=1.0, a_x_min=0.5, a_y_max=1.0, j_x_max=1.0,
              j_y_max=1.0), "a_x_min: must be negative"),
        (dict(preset="custom", a_y_max=math.nan), "a_y_max: must be a finite number"),
        (dict(preset="custom", j_x_max=0.0), "j_x_max: must be positive"),
        (dict(preset="custom", a_y_max=12.0), "beyond what tyres allow"),
        (dict(preset="cautious", a_y_max=2.0), "preset 'cautious' fixes it"),
        (dict(a_x_max=30.0), "a_x_max"),
    ]
    for request, reason in bad:
        res = set_atomic(client, **request)
        assert not res.successful, request
        assert reason in res.reason, (request, res.reason)
        assert get_values(client)["preset"] == "cautious"
    # a value of the wrong type is refused by the parameter layer itself
    res = set_atomic(client, a_y_max="fast")
    assert not res.successful
    assert get_values(client) == vals
    assert watcher.count() == published and watcher.last() == preset("cautious")

    # a custom OPM, all values in one call; and a single value (ros2 param set), int accepted
    res = set_atomic(client, preset="custom", a_x_max=1.0, a_x_min=-1.2, a_y_max=1.5,
                     j_x_max=0.8, j_y_max=0.8)
    assert res.successful, res.reason
    res = client.call(SetParameters, f"{NODE}/set_parameters", SetParameters.Request(
        parameters=[Parameter("a_y_max", value=2).to_parameter_msg()]))
    assert res.results[0].successful, res.results[0].reason
    want = (1.0, -1.2, 2.0, 0.8, 0.8)
    client.wait_for(lambda: watcher.last().as_tuple() == want, what="custom published")

    # a subscriber that starts now gets the latched OPM at once
    late = Watcher(client)
    client.wait_for(lambda: late.last() is not None, timeout=5.0, what="late subscriber")
    assert late.last().as_tuple() == want and late.count() == 1

    # restart: the last accepted preference comes back
    assert node.stop() == 0, node.output()
    restarted = Watcher(client)
    start(procs, state)
    client.wait_for(lambda: restarted.last() is not None, what="OPM after restart")
    assert restarted.last().as_tuple() == want
    assert get_values(client)["preset"] == "custom"


@pytest.mark.parametrize("content", ["{{{ corrupt", "preset: custom\nvalues: {a_x_max: -3}\n"])
def test_corrupt_state_falls_back_to_default(procs, client, tmp_path, content):
    state = tmp_path / "pref.yaml"
    state.write_text(content)
    node = start(procs, state, preset="aggressive")
    watcher = Watcher(client)
    client.wait_for(lambda: watcher.last() is not None, what="OPM")
    assert watcher.last() == preset("aggressive")
    assert node.alive()
    client.wait_for(lambda: "using the configured default" in node.output(), what="warning")
    assert "WARN" in node.output()


def test_invalid_configured_default_refuses_to_start(procs, tmp_path):
    node = start(procs, tmp_path / "p.yaml", preset="warp_speed")
    assert node.proc.wait(30) != 0
    assert "unknown preset 'warp_speed'" in node.output()


def test_active_preset_name_topic(procs, client, tmp_path):
    start(procs, tmp_path / "p.yaml", preset="public_transport")
    names = []
    client.node.create_subscription(String, topics.OPM_ACTIVE_PRESET,
                                    lambda m: names.append(m.data), LATCHED)
    client.wait_for(lambda: names, what="preset name")
    assert names[-1] == "public_transport"


def _pref_cli(*args, timeout=60):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "opm_control.pref", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_user_presets_learn_apply_and_a_corrupt_file(procs, client, tmp_path):
    """The passenger's own presets (issue 15 item 3): loaded and validated at start (a bad
    entry left out with its reason), chosen like a built-in one; `pref learn DRIVE --name
    NAME --apply` learns from a drive, saves the preset into the node's file and makes it
    active in one atomic call; a file that becomes corrupt is reported and ignored, the
    node keeps running and refuses its presets by name."""
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from test_learn import synthetic

    from opm_control.learn import write_csv
    from opm_control.opm import OPM
    user = tmp_path / "user_presets.yaml"
    user.write_text("version: 1\npresets:\n"
                    "  my_style: {values: [1.1, -1.2, 1.3, 0.7, 0.6], source: test}\n"
                    "  cautious: {values: [1.0, -1.0, 1.0, 0.5, 0.5]}\n"
                    "  broken: {values: [1.0, 1.0, 1.0, 0.5, 0.5]}\n")
    node = start(procs, tmp_path / "pref.yaml", user_presets_file=str(user))
    watcher = Watcher(client)
    client.wait_for(lambda: watcher.last() is not None, what="the latched default OPM")
    res = set_atomic(client, preset="my_style")
    assert res.successful, res.reason
    client.wait_for(lambda: watcher.last() == OPM(1.1, -1.2, 1.3, 0.7, 0.6), what="my_style")
    out = node.output()
    assert "user preset 'cautious' left out: name: 'cautious' is a built-in preset" in out
    assert "user preset 'broken' left out: a_x_min: must be negative" in out
    assert not set_atomic(client, preset="broken").successful

    drive = tmp_path / "drive.csv"
    write_csv(drive, synthetic(noise=0.05))
    png = tmp_path / "gg.png"
    done = _pref_cli("learn", str(drive), "--name", "learnt", "--apply", "--png", str(png))
    assert done.returncode == 0, done.stdout + done.stderr
    from PIL import Image
    with Image.open(png) as im:
        assert im.size == (720, 640), im.size
    assert "accepted, active: learnt" in done.stdout, done.stdout
    assert "closest of the paper's styles" in done.stdout
    vals = get_values(client)
    assert vals["preset"] == "learnt"
    assert vals["a_x_max"] == pytest.approx(1.2, rel=0.05)
    listed = _pref_cli("list", "--presets-file", str(user))
    assert "learnt" in listed.stdout and "my_style" in listed.stdout, listed.stdout
    assert "(user," in listed.stdout

    # the configured default may name a user preset too
    assert node.stop() == 0, node.output()
    restarted = Watcher(client)
    node = start(procs, tmp_path / "other_state.yaml", user_presets_file=str(user),
                 preset="my_style", restore_last=False)
    client.wait_for(lambda: restarted.last() == OPM(1.1, -1.2, 1.3, 0.7, 0.6),
                    what="my_style at start-up")

    user.write_text("{{{ corrupt")
    res = set_atomic(client, preset="learnt")
    assert not res.successful and "unknown preset 'learnt'" in res.reason
    assert get_values(client)["preset"] == "my_style"      # what is active stays
    client.wait_for(lambda: "not valid YAML, ignored" in node.output(), what="the warning")
    assert node.alive()
