"""The package also builds the ROS way: colcon, then the executable `ros2 run` would start."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from std_msgs.msg import Float64MultiArray

from opm_control import topics
from opm_control.opm import preset
from opm_control.ros.convert import opm_from_msg
from opm_control.ros.qos import LATCHED

ROOT = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).parent / "colcon"
pytestmark = [pytest.mark.ros, pytest.mark.slow]


def tracked_copy(dst: Path) -> Path:
    """The package as git would check it out (no venv, no build output) in dst/src."""
    src = dst / "src" / "opm_control"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    return src


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    src = tracked_copy(ws)
    listed = subprocess.run([str(COLCON), "list", "--base-paths", str(src)], cwd=ws,
                            capture_output=True, text=True, check=True).stdout
    assert "(ros.ament_python)" in listed, listed  # not silently a plain python package
    build = subprocess.run(
        [str(COLCON), "build", "--base-paths", str(src), "--build-base", str(ws / "build"),
         "--install-base", str(ws / "install"), "--event-handlers", "console_direct-"],
        cwd=ws, capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    return ws / "install"


def ros_env(install: Path) -> dict:
    """What sourcing install/setup.sh gives, with the venv's prefix kept on the path."""
    env = dict(os.environ)
    prefix = install / "opm_control"
    site = next(prefix.glob("lib/python3*/site-packages"))
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), sys.prefix])
    env["PYTHONPATH"] = str(site)
    return env


def test_share_directory_and_executables(colcon_install):
    env = ros_env(colcon_install)
    out = subprocess.run(
        [sys.executable, "-c",
         "from ament_index_python.packages import get_package_share_directory as g;"
         "import opm_control.paths as p; print(g('opm_control')); print(p.config_path('x'));"
         "print(p.__file__)"],
        env=env, cwd=colcon_install, capture_output=True, text=True, check=True).stdout.split()
    share = colcon_install / "opm_control" / "share" / "opm_control"
    assert out[0] == str(share)
    assert out[1] == str(share / "config" / "x")
    assert out[2].startswith(str(colcon_install))  # the built copy, not the checkout
    assert (share / "config" / "opm_presets.yaml").is_file()
    assert (share / "package.xml").is_file()
    marker = colcon_install / "opm_control/share/ament_index/resource_index/packages/opm_control"
    assert marker.is_file()
    assert os.access(colcon_install / "opm_control/lib/opm_control/preference", os.X_OK)


def test_ros2_run_preference(colcon_install, procs, client, tmp_path):
    env = ros_env(colcon_install)
    exe = colcon_install / "opm_control" / "lib" / "opm_control" / "preference"
    got = []
    client.node.create_subscription(Float64MultiArray, topics.OPM_ACTIVE,
                                    lambda m: got.append(opm_from_msg(m)), LATCHED)
    node = procs.start([str(exe), "--ros-args", "-p", "preset:=aggressive",
                        "-p", f"state_file:={tmp_path / 'p.yaml'}"], "colcon_preference", env=env)
    client.wait_for(lambda: got, timeout=30, what="OPM from the colcon-built node")
    assert got[-1] == preset("aggressive")
    assert node.alive()
