"""Package metadata: package.xml as catkin_pkg reads it, entry points, launch file, config."""
import ast
import importlib
from pathlib import Path

from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parent.parent
ALL_NODES = {"preference", "planner", "lane_change", "controller", "can_bridge", "mock_vehicle"}


def literal(path: Path, name: str):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == name
                                                for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError(f"{name} not found in {path}")


def test_package_xml_is_ament_python_format3_with_run_depends():
    pkg = parse_package(str(ROOT / "package.xml"))
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    assert pkg.licenses and pkg.maintainers
    run = {d.name for d in pkg.exec_depends}
    for dep in ["rclpy", "std_msgs", "rcl_interfaces", "diagnostic_msgs", "python3-numpy",
                "python3-can", "python3-casadi", "python3-filterpy", "python3-cantools"]:
        assert dep in run, dep


def test_entry_points_are_nodes_with_main():
    nodes = literal(ROOT / "setup.py", "NODES")
    assert "preference" in nodes and set(nodes) <= ALL_NODES
    for name in nodes:
        module = importlib.import_module(f"opm_control.nodes.{name}")
        assert callable(module.main), name


def test_launch_file_starts_every_node():
    launched = {exe for exe, _ in literal(ROOT / "launch" / "opm_control.launch.py", "NODES")}
    assert launched == set(literal(ROOT / "setup.py", "NODES"))


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = (ROOT / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/opm_control" in cfg
    assert (ROOT / "resource" / "opm_control").is_file()
