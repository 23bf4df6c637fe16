"""The node launcher of the vcan0 drive (opm_control.tools.closed_loop._Launcher, run_drive
preload): one process imports the nodes, each node is forked from it as a process of its own.
Runs on any host (no vcan0 needed): a node forked, in a session of its own, its output in its
log, stopped by SIGINT with its exit status reported; a node that cannot start reports a
non-zero one.
"""
from __future__ import annotations

import os

import pytest

from opm_control.tools.closed_loop import _env, _Launcher, _Proc
from rosutil import ClientNode

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def test_launcher_forks_a_node_and_reports_its_end(tmp_path):
    env = _env(tmp_path, int(os.environ.get("ROS_DOMAIN_ID", "0") or 0))
    launcher = _Launcher(["preference"], env, tmp_path, [], modules=())
    procs = []
    try:
        launcher.wait_ready(120)
        state = tmp_path / "preference.yaml"
        node = _Proc("preference", ["--ros-args", "-p", "restore_last:=false",
                                    "-p", f"state_file:={state}"], env, tmp_path,
                     launcher=launcher)
        procs.append(node)
        ClientNode.wait_for(lambda: "active preference" in node.tail(), 60,
                            "the forked node to start")
        assert node.alive()
        pid = node.proc.pid
        assert os.getsid(pid) == pid, "the node has no session of its own"
        assert os.getppid() != pid and launcher.proc.pid != pid
        node.interrupt()
        assert node.proc.wait(20) == 0, node.tail()
        assert not node.alive()

        bad = _Proc("preference", ["--ros-args", "-p", "preset:=no_such_preset",
                                   "-p", "restore_last:=false", "-p", f"state_file:={state}"],
                    env, tmp_path, launcher=launcher)
        procs.append(bad)
        assert bad.proc.wait(60) != 0, bad.tail()
        assert "cannot start" in bad.tail(), bad.tail()
    finally:
        for p in procs:
            p.kill()
        launcher.close()
    assert launcher.proc.returncode == 0, launcher.tail()
