"""Passenger CLI: set or show the driving-style preference of a running `opm_preference` node,
or learn one from a recorded drive.

    python -m opm_control.pref cautious                       # a preset (or a user preset)
    python -m opm_control.pref custom 1.0 -1.2 1.5 0.8 0.8    # a_x_max a_x_min a_y_max j_x_max j_y_max
    python -m opm_control.pref show                           # the active preference
    python -m opm_control.pref list                           # the presets (no node needed)
    python -m opm_control.pref learn drive.mcap --name my_style [--apply] [--png gg.png]

Setting makes one set_parameters_atomically call: all values are taken or none, and a refusal
prints the node's reason. `learn` reads a drive (an MCAP, a rosbag2 folder or a CSV
t,a_x,a_y,v[,yaw_rate]), prints the learnt OPM with its intervals and the closest of the
paper's styles, draws the drive's G-G diagram with the learnt box (a PNG), saves it as a user
preset (--name, into the node's user presets file with --apply, else --presets-file or the
default one) and, with --apply, makes it the active preference. Exit code: 0 accepted, 1
refused (by the node, or a drive that cannot be learnt from), 2 no answer from the node, 64
bad usage.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .opm import CUSTOM, FIELDS, UNITS, load_presets
from .preference import PRESET_KEY
from .topics import PREFERENCE_NODE

EXIT_REFUSED, EXIT_NO_NODE, EXIT_USAGE = 1, 2, 64


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad usage: one line, the documented exit code
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m opm_control.pref", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--node", default="/" + PREFERENCE_NODE, help="preference node (%(default)s)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for the node (%(default)s)")
    p.add_argument("choice", help="a preset name, 'custom', 'show', 'list' or 'learn'")
    p.add_argument("values", nargs="*",
                   help=f"with 'custom': {' '.join(FIELDS)}; with 'learn': the drive")
    learn = p.add_argument_group("learn")
    learn.add_argument("--name", help="save the learnt OPM as this user preset")
    learn.add_argument("--apply", action="store_true",
                       help="make the learnt OPM (saved under --name) the active preference")
    learn.add_argument("--png", help="where to draw the drive's G-G diagram with the learnt "
                       "box (default: NAME_gg.png, or learnt_gg.png, in this folder)")
    learn.add_argument("--no-png", action="store_true", help="draw no G-G diagram")
    learn.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--presets-file", help="the user presets file (default: the node's with "
                   "--apply, else $ROS_HOME/opm_control/user_presets.yaml)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    learning = args.choice == "learn"
    if not learning and (args.name or args.apply or args.png or args.json or args.no_png):
        print("--name, --apply, --png, --no-png and --json go with 'learn'", file=sys.stderr)
        return EXIT_USAGE
    if args.choice == "list":
        return _list(args)
    if learning:
        if len(args.values) != 1:
            print("learn needs one drive: an MCAP, a rosbag2 folder or a CSV", file=sys.stderr)
            return EXIT_USAGE
        if args.apply and not args.name:
            print("--apply needs --name (the user preset it is saved as)", file=sys.stderr)
            return EXIT_USAGE
        return _learn(args)
    values: list[float] = []
    if args.choice == CUSTOM:
        if len(args.values) != len(FIELDS):
            print(f"custom needs {len(FIELDS)} values: {' '.join(FIELDS)}", file=sys.stderr)
            return EXIT_USAGE
        try:
            values = [float(v) for v in args.values]
        except ValueError:
            print(f"custom needs numbers, got {' '.join(args.values)}", file=sys.stderr)
            return EXIT_USAGE
    elif args.values:
        print(f"only 'custom' takes values (got {args.choice!r})", file=sys.stderr)
        return EXIT_USAGE
    with _Client(args) as client:
        return client.set_and_show(args.choice, values)


def _list(args) -> int:
    from .preference import default_user_presets_file, load_user_presets
    builtin = load_presets()
    for name, preset in sorted(builtin.items()):
        print(f"{name:22s} {preset.opm}")
    path = Path(args.presets_file) if args.presets_file else default_user_presets_file()
    user, errors = load_user_presets(path, builtin)
    for name, preset in sorted(user.items()):
        print(f"{name:22s} {preset.opm}  (user, {path})")
    for e in errors:
        print(f"warning: {e}", file=sys.stderr)
    return 0


def _learn(args) -> int:
    from .learn import LearnError, learn, read_recording
    from .preference import (RequestError, check_user_preset_name,
                             default_user_presets_file, save_user_preset)
    builtin = load_presets()
    if args.name:
        try:
            check_user_preset_name(args.name, builtin)
        except RequestError as exc:
            print(f"refused: {exc}", file=sys.stderr)
            return EXIT_USAGE
    try:
        result = learn(read_recording(args.values[0]))
    except LearnError as exc:
        print(f"cannot learn from {args.values[0]}: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(result.as_dict(), indent=1))
    else:
        print(_describe(result))
    if not args.no_png:
        from .tools.plots import learnt_gg_figure
        png = args.png or f"{args.name or 'learnt'}_gg.png"
        fig = learnt_gg_figure(result, title=f"{Path(args.values[0]).name}: "
                               f"{args.name or 'the learnt OPM'}")
        fig.savefig(png)
        print(f"G-G diagram: {png}", file=sys.stderr)
    if not args.name:
        return 0
    source = (f"learnt from {result.source} ({result.percentile:g}th percentile of "
              + ", ".join(f"{v.events} {k}" for k, v in result.limits.items()) + " events)")
    extra = {"intervals": {k: [round(x, 4) for x in v.interval]
                           for k, v in result.limits.items()},
             "closest_style": result.style}
    with _Client(args) if args.apply else _NoClient() as client:
        if args.presets_file:
            path = Path(args.presets_file)
        elif args.apply:
            found = client.parameter("user_presets_file")
            if found is None:
                return EXIT_NO_NODE
            path = Path(found) if found else default_user_presets_file()
        else:
            path = default_user_presets_file()
        try:
            save_user_preset(path, args.name, result.opm, source, builtin, extra)
        except (RequestError, OSError) as exc:
            print(f"cannot save the user preset {args.name!r} in {path}: {exc}",
                  file=sys.stderr)
            return EXIT_REFUSED
        print(f"saved as user preset {args.name!r} in {path}", file=sys.stderr)
        if not args.apply:
            return 0
        return client.set_and_show(args.name, [])


def _describe(result) -> str:
    lines = [f"learnt from {result.source} ({result.estimate.t[-1] - result.estimate.t[0]:.0f}"
             f" s; IMU noise {result.estimate.noise_x:.3f} / {result.estimate.noise_y:.3f} "
             f"m/s^2, bias {result.estimate.bias_x:+.3f} / {result.estimate.bias_y:+.3f} m/s^2)",
             f"  {'limit':8s} {'learnt':>8s}   {int(round(100 * result.confidence))} % interval"
             f"       events  from"]
    for name, lim in result.limits.items():
        lo, hi = lim.interval
        lines.append(f"  {name:8s} {lim.value:8.3f}   [{lo:7.3f}, {hi:7.3f}] {UNITS[name]:6s}"
                     f" {lim.events:5d}  {lim.source}")
    lines.append(f"  each limit: the {result.percentile:g}th percentile of its events")
    lines.append(f"closest of the paper's styles: {result.style} (RMS log ratio "
                 f"{result.style_distance:.2f})")
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(lines)


class _NoClient:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _Client:
    """The preference node's parameter services, from a short-lived node of this CLI."""

    def __init__(self, args):
        self.args = args

    def __enter__(self):
        import rclpy
        rclpy.init(args=None)
        self.node = rclpy.create_node("opm_pref_cli", start_parameter_services=False)
        return self

    def __exit__(self, *exc):
        import rclpy
        self.node.destroy_node()
        rclpy.shutdown()
        return False

    def call(self, srv_type, name, request):
        import rclpy
        client = self.node.create_client(srv_type, f"{self.args.node}/{name}")
        if not client.wait_for_service(timeout_sec=self.args.timeout):
            return None
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=self.args.timeout)
        return future.result()

    def _no_answer(self) -> int:
        print(f"no answer from {self.args.node} within {self.args.timeout:g} s", file=sys.stderr)
        return EXIT_NO_NODE

    def get(self, names: list[str]) -> dict | None:
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import Parameter
        res = self.call(GetParameters, "get_parameters", GetParameters.Request(names=names))
        if res is None:
            return None
        return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                for n, v in zip(names, res.values)}

    def parameter(self, name: str):
        got = self.get([name])
        if got is None:
            self._no_answer()
            return None
        return got[name]

    def set_and_show(self, choice: str, values: list[float]) -> int:
        from rcl_interfaces.srv import SetParametersAtomically
        from rclpy.parameter import Parameter
        if choice != "show":
            params = [Parameter(PRESET_KEY, value=choice)]
            if choice == CUSTOM:
                params += [Parameter(f, value=float(v)) for f, v in zip(FIELDS, values)]
            req = SetParametersAtomically.Request(
                parameters=[p.to_parameter_msg() for p in params])
            res = self.call(SetParametersAtomically, "set_parameters_atomically", req)
            if res is None:
                return self._no_answer()
            if not res.result.successful:
                print(f"refused: {res.result.reason}")
                return EXIT_REFUSED
        names = [PRESET_KEY, *FIELDS]
        got = self.get(names)
        if got is None:
            return self._no_answer()
        verb = "active" if choice == "show" else "accepted, active"
        print(f"{verb}: {got[PRESET_KEY]} "
              + " ".join(f"{f}={got[f]:g} {UNITS[f]}" for f in FIELDS))
        return 0


def cli() -> None:
    """The `pref` console script (`ros2 run opm_control pref cautious`)."""
    raise SystemExit(main())


if __name__ == "__main__":
    cli()
