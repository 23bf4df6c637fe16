"""The layering rule: core modules never import rclpy or ROS message packages."""
import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "opm_control"
ROS_MODULES = {"rclpy", "std_msgs", "std_srvs", "geometry_msgs", "nav_msgs", "sensor_msgs",
               "trajectory_msgs", "diagnostic_msgs", "visualization_msgs", "rcl_interfaces",
               "rosgraph_msgs", "builtin_interfaces"}
# Adapters and tools that talk to ROS; everything else is core.
ROS_SIDE = {"ros", "nodes", "pref.py", "tools"}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_modules_do_not_import_ros():
    core = [p for p in PKG.rglob("*.py")
            if p.relative_to(PKG).parts[0] not in ROS_SIDE]
    assert any(p.name == "opm.py" for p in core)
    offenders = {str(p.relative_to(PKG)): sorted(imported_roots(p) & ROS_MODULES)
                 for p in core if imported_roots(p) & ROS_MODULES}
    assert not offenders, f"core modules importing ROS: {offenders}"
