"""Package metadata: package.xml as catkin_pkg reads it, entry points, launch file, config."""
import ast
import importlib
import importlib.util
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


def _run_launch_file(monkeypatch):
    """generate_launch_description() of the launch file against recording stand-ins of the
    launch API (launch and launch_ros are not on PyPI): what it declares and starts."""
    import sys
    import types

    class Recorded:
        def __init__(self, *args, **kwargs):
            self.args, self.kwargs = args, kwargs

    class LaunchConfiguration(Recorded):
        def __eq__(self, other):
            return isinstance(other, LaunchConfiguration) and self.args == other.args

        def __hash__(self):
            return hash(self.args)

    fakes = {"launch": {"LaunchDescription": Recorded},
             "launch.actions": {"DeclareLaunchArgument": Recorded},
             "launch.conditions": {"IfCondition": Recorded},
             "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
             "launch_ros": {}, "launch_ros.actions": {"Node": Recorded},
             "ament_index_python": {}, "ament_index_python.packages": {
                 "get_package_share_directory": lambda name: f"/share/{name}"}}
    for name, attrs in fakes.items():
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attrs))
    spec = importlib.util.spec_from_file_location("opm_launch",
                                                  ROOT / "launch" / "opm_control.launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    entities = module.generate_launch_description().args[0]
    declared = {e.args[0]: e.kwargs for e in entities if not e.kwargs.get("package")}
    nodes = {e.kwargs["executable"]: e.kwargs for e in entities if e.kwargs.get("package")}
    return declared, nodes, LaunchConfiguration


LAUNCH_ARGUMENTS = ("params_file", "use_mock", "use_sim_time", "can_interface", "can_channel",
                    "route_file", "namespace")


def test_launch_arguments_reach_the_nodes_parameters(monkeypatch):
    """Every argument of issue 14 is declared with a default and a description, documented in
    docs/nodes.md, and reaches the parameters it names on the nodes it concerns."""
    declared, nodes, Arg = _run_launch_file(monkeypatch)
    assert set(declared) == set(LAUNCH_ARGUMENTS)
    for name, kw in declared.items():
        assert kw.get("default_value") is not None and kw.get("description"), name
    assert declared["params_file"]["default_value"] == "/share/opm_control/config/params.yaml"
    assert declared["use_mock"]["default_value"] == "true"
    assert set(nodes) == set(literal(ROOT / "setup.py", "NODES"))
    docs = (ROOT / "docs" / "nodes.md").read_text().split("\n## Launch\n", 1)[1]
    docs = docs.split("\n## ", 1)[0]
    for name in LAUNCH_ARGUMENTS:
        assert f"| `{name}` | `{declared[name]['default_value']}` |" in docs.replace(
            "`<share>/config/params.yaml`", "`/share/opm_control/config/params.yaml`"), name

    def params(exe):
        files, extra = nodes[exe]["parameters"]
        assert files == Arg("params_file"), exe
        return extra
    for exe, kw in nodes.items():
        assert kw["namespace"] == Arg("namespace"), exe
        if exe != "mock_vehicle":
            assert params(exe)["use_sim_time"] == Arg("use_sim_time"), exe
    for exe in ("can_bridge", "mock_vehicle"):
        assert params(exe)["interface"] == Arg("can_interface"), exe
        assert params(exe)["channel"] == Arg("can_channel"), exe
    assert params("mock_vehicle")["publish_clock"] == Arg("use_sim_time")
    assert "use_sim_time" not in params("mock_vehicle")     # the clock's source
    assert params("lane_change")["route_file"] == Arg("route_file")
    assert params("planner")["route_file"] == ""             # it plans on lane_change's path
    assert nodes["mock_vehicle"]["condition"].args == (Arg("use_mock"),)
    assert all(kw["condition"] is None for exe, kw in nodes.items() if exe != "mock_vehicle")
    # the parameters the arguments set exist in params.yaml (the nodes declare them)
    from opm_control.ros.params import defaults
    for exe, name in (("can_bridge", "interface"), ("can_bridge", "channel"),
                      ("mock_vehicle", "interface"), ("mock_vehicle", "publish_clock"),
                      ("lane_change", "route_file")):
        assert name in defaults(exe), (exe, name)


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = (ROOT / "setup.cfg").read_text()
    assert "install_scripts=$base/lib/opm_control" in cfg
    assert (ROOT / "resource" / "opm_control").is_file()


#: the rosdep key of each third-party module the package imports (module -> package.xml key)
ROSDEP_KEYS = {
    "ament_index_python": "ament_index_python", "builtin_interfaces": "builtin_interfaces",
    "can": "python3-can", "cantools": "python3-cantools", "casadi": "python3-casadi",
    "diagnostic_msgs": "diagnostic_msgs", "filterpy": "python3-filterpy",
    "geometry_msgs": "geometry_msgs", "nav_msgs": "nav_msgs", "numpy": "python3-numpy",
    "rcl_interfaces": "rcl_interfaces", "rclpy": "rclpy", "rosgraph_msgs": "rosgraph_msgs",
    "scipy": "python3-scipy", "sensor_msgs": "sensor_msgs", "std_msgs": "std_msgs",
    "std_srvs": "std_srvs", "trajectory_msgs": "trajectory_msgs", "yaml": "python3-yaml",
    "launch": "launch", "launch_ros": "launch_ros", "matplotlib": "python3-matplotlib",
    "mcap": "python3-mcap", "mcap_ros2": "python3-mcap-ros2-support",
    "rosbags": "python3-rosbags",
}


def _third_party_imports(folders) -> set[str]:
    import sys
    mods = set()
    for folder in folders:
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    mods |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods.add(node.module.split(".")[0])
    return {m for m in mods if m not in sys.stdlib_module_names and m != "opm_control"}


def test_package_xml_declares_every_import_and_nothing_unused():
    """Every third-party module the installed code (opm_control/, launch/) imports has its
    exec_depend, and every exec_depend is imported (rosdep installs what runs)."""
    run = {d.name for d in parse_package(str(ROOT / "package.xml")).exec_depends}
    imported = _third_party_imports(["opm_control", "launch"])
    unknown = imported - set(ROSDEP_KEYS)
    assert not unknown, f"imported, no rosdep key in this test's table: {sorted(unknown)}"
    needed = {ROSDEP_KEYS[m] for m in imported}
    assert needed - run == set(), f"imported but not in package.xml: {sorted(needed - run)}"
    assert run - needed == set(), f"in package.xml but never imported: {sorted(run - needed)}"


def test_console_scripts_for_the_command_line_tools():
    tools = literal(ROOT / "setup.py", "TOOLS")
    assert set(tools) == {"pref", "plan"}
    for name, target in tools.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name
    # installed into the venv's bin/ (what `ros2 run opm_control pref` finds under lib/)
    import shutil
    import subprocess
    import sys
    exe = Path(sys.prefix) / "bin" / "pref"
    assert exe.is_file() or shutil.which("pref"), "pref is not installed (make install)"
    out = subprocess.run([str(exe), "list"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "cautious" in out.stdout, out.stderr
    bad = subprocess.run([str(exe), "--no-such-flag"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 64, (bad.returncode, bad.stderr)      # bad usage, as documented
    assert len(bad.stderr.strip().splitlines()) == 1


def _docs_ranges() -> dict[str, dict[str, str]]:
    """node section -> parameter name -> the range cell of docs/nodes.md's Parameters table."""
    import re
    out: dict[str, dict[str, str]] = {}
    sec, in_params = None, False
    row = re.compile(r"^\| ((?:`[^`]+`(?:, )?)+) \|[^|]*\| .+? \| (.+?) \| ")
    for ln in (ROOT / "docs" / "nodes.md").read_text().splitlines():
        m = re.match(r"^## (\w+)", ln)
        if m:
            sec, in_params = m.group(1), False
        if ln.startswith("### "):
            in_params = ln.strip() == "### Parameters"
        m = row.match(ln) if in_params else None
        if m:
            names = re.findall(r"`([^`]+)`", m.group(1))
            cells = re.findall(r"—|\[[^\]]*\]", m.group(2)) or [m.group(2)]
            if len(cells) == 1:                     # one range for every name of the row
                cells = cells * len(names)
            assert len(cells) == len(names), ln
            out.setdefault(sec, {}).update(zip(names, cells))
    return out


def test_parameter_ranges_match_the_docs():
    """Every numeric parameter of every node has an inclusive range in its descriptor (the
    node's RANGES, mock_vehicle's WRITABLE), written in docs/nodes.md's tables as
    format_range() writes it; every parameter of params.yaml has a row there."""
    from opm_control.nodes import can_bridge, controller, lane_change, mock_vehicle, planner
    from opm_control.ros.params import defaults, format_range
    docs = _docs_ranges()
    modules = {"planner": planner, "lane_change": lane_change, "can_bridge": can_bridge,
               "controller": controller, "mock_vehicle": mock_vehicle}
    for name, module in modules.items():
        ranges = dict(module.RANGES)
        if name == "mock_vehicle":
            ranges.update({k: (lo, hi) for k, (_, lo, hi) in module.WRITABLE.items()
                           if lo is not None})
        params = defaults(name)
        for key, value in params.items():
            assert key in docs[name], (name, key)
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            assert (key in ranges) == numeric, (name, key)
            assert docs[name][key] == format_range(ranges.get(key)), (name, key, docs[name][key])
            if numeric:
                lo, hi = ranges[key]
                assert lo <= value <= hi, (name, key)
    assert docs["preference"]["diagnostics_period"] == "[0.01, 60]"


def test_descriptor_carries_the_range_and_the_read_only_flag():
    import pytest
    from opm_control.ros.params import descriptor
    d = descriptor("lanes", 2, bounds=(1, 10))
    assert d.read_only and d.description == "lanes"
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (1, 10)
    assert not d.floating_point_range
    d = descriptor("margin", 0.2, read_only=False, bounds=(0.0, 0.9))
    assert not d.read_only and d.floating_point_range[0].to_value == 0.9
    assert not descriptor("frame", "map").floating_point_range
    with pytest.raises(ValueError, match="outside its range"):
        descriptor("margin", 1.5, bounds=(0.0, 0.9))
