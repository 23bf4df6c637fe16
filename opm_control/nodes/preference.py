"""Node `opm_preference`: the passenger's driving-style preference (docs/nodes.md#preference).

The passenger changes it with the standard parameter services, one request for all values:
    ros2 param set /opm_preference preset cautious
    python -m opm_control.pref custom 1.0 -1.2 1.5 0.8 0.8
The active OPM is published latched on /opm/active; the last accepted one is saved to a state
file and restored at start-up.
"""
from __future__ import annotations

from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, String

from .. import topics
from ..opm import CUSTOM, DESCRIPTIONS, FIELDS, PRESETS_FILE, UNITS, load_limits, load_presets
from ..paths import config_path
from ..preference import (PRESET_KEY, Preference, RequestError, StateFileError,
                          default_state_file, default_user_presets_file, expand_request,
                          load_state, load_user_presets, resolve_request, save_state)
from ..ros.convert import opm_to_msg
from ..ros.mcap_tap import MCAP_FILE_DESCRIPTION, open_tap
from ..ros.params import declare as declare_from_config
from ..ros.params import COMMON_RANGES
from ..ros.params import defaults
from ..ros.qos import LATCHED
from ..ros.runner import run

OWN = set(FIELDS) | {PRESET_KEY}


class PreferenceNode(Node):
    def __init__(self) -> None:
        super().__init__(topics.PREFERENCE_NODE)
        cfg = declare_from_config(self, {
            "presets_file": "presets YAML; empty: config/opm_presets.yaml",
            "state_file": "where the last accepted preference is kept; empty: "
                          "$ROS_HOME/opm_control/preference.yaml",
            "user_presets_file": "the passenger's own presets (pref learn); empty: "
                                 "user_presets.yaml beside state_file",
            "restore_last": "restore the last accepted preference at start-up",
            "diagnostics_period": "seconds between /diagnostics messages",
            "mcap_file": MCAP_FILE_DESCRIPTION,
        }, section=topics.PREFERENCE_NODE, skip={PRESET_KEY},
            ranges=COMMON_RANGES)
        path = Path(cfg["presets_file"]) if cfg["presets_file"] else config_path(PRESETS_FILE)
        self._builtin = load_presets(path)
        self._limits = load_limits(path)
        self._state_file = (Path(cfg["state_file"]) if cfg["state_file"]
                            else default_state_file())
        self._user_file = (Path(cfg["user_presets_file"]) if cfg["user_presets_file"]
                           else default_user_presets_file(self._state_file))
        self._user_stamp: tuple | None = None
        self._user_errors: list[str] = []
        self._presets = dict(self._builtin)
        self._reload_user_presets()
        restore = cfg["restore_last"]
        period = cfg["diagnostics_period"]

        preset_name = self.declare_parameter(
            PRESET_KEY, defaults(topics.PREFERENCE_NODE)[PRESET_KEY], ParameterDescriptor(
                description=f"preset name ({', '.join(sorted(self._presets))}) or "
                            f"'{CUSTOM}' to use the five values")).value
        fallback = self._presets.get(preset_name) or next(iter(self._presets.values()))
        configured_values = {
            f: self.declare_parameter(
                f, getattr(fallback.opm, f),
                ParameterDescriptor(description=f"{DESCRIPTIONS[f]}, {UNITS[f]}")).value
            for f in FIELDS}
        seed = Preference(fallback.name, fallback.opm)
        request = {PRESET_KEY: preset_name, **(configured_values if preset_name == CUSTOM else {})}
        try:  # the configured default must itself be valid: refuse to start otherwise
            configured = resolve_request(seed, request, self._presets, self._limits)
        except RequestError as exc:
            raise ValueError(f"configured preference is invalid: {exc}") from exc

        self._active = configured
        if restore:
            try:
                self._active = load_state(self._state_file, self._presets, self._limits)
                self.get_logger().info(
                    f"restored the last preference from {self._state_file}: "
                    f"{self._active.describe()}")
            except StateFileError as exc:
                if self._state_file.exists():
                    self.get_logger().warning(
                        f"{exc}; using the configured default {configured.describe()}")
                else:
                    self.get_logger().info(f"{exc}; using the configured default")
        self._pending: Preference | None = None
        self._accepted = 0
        self._refused = 0
        self._last_refusal = ""
        self._persist_error = ""
        self._sync_parameters()

        self._pub_opm = self.create_publisher(Float64MultiArray, topics.OPM_ACTIVE, LATCHED)
        self._pub_name = self.create_publisher(String, topics.OPM_ACTIVE_PRESET, LATCHED)
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        open_tap(str(cfg["mcap_file"]), self)   # (every publisher above)
        self.add_pre_set_parameters_callback(self._expand)
        self.add_on_set_parameters_callback(self._judge)
        self.add_post_set_parameters_callback(self._apply)
        self._publish()
        self.create_timer(float(period), self._publish_diagnostics)
        self.get_logger().info(f"active preference: {self._active.describe()}")

    # -- parameter callbacks: expand -> judge (atomic accept or refuse) -> apply ---------------
    def _reload_user_presets(self) -> None:
        """Read the user presets file again if it changed (pref learn --name writes it while
        this node runs); a corrupt file or entry is reported and left out, never fatal."""
        try:
            st = self._user_file.stat()
            stamp = (st.st_mtime_ns, st.st_size)
        except OSError:
            stamp = None
        if stamp == self._user_stamp:
            return
        self._user_stamp = stamp
        user, errors = load_user_presets(self._user_file, self._builtin, self._limits)
        self._presets = {**self._builtin, **user}
        for e in errors:
            if e not in self._user_errors:
                self.get_logger().warning(e)
        self._user_errors = errors
        if user:
            self.get_logger().info(f"user presets from {self._user_file}: "
                                   f"{', '.join(sorted(user))}")

    def _expand(self, params: list[Parameter]) -> list[Parameter]:
        own = {p.name: p.value for p in params if p.name in OWN}
        if not own:
            return params
        self._reload_user_presets()
        full = expand_request(own, self._presets)
        others = [p for p in params if p.name not in OWN]
        out = []
        for name, value in full.items():
            if name in FIELDS and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)  # '2' means 2.0 m/s^2, not a type error
            out.append(Parameter(name, value=value))
        return others + out

    def _judge(self, params: list[Parameter]) -> SetParametersResult:
        own = {p.name: p.value for p in params if p.name in OWN}
        if not own:
            return SetParametersResult(successful=True)
        try:
            self._pending = resolve_request(self._active, own, self._presets, self._limits)
        except RequestError as exc:
            self._pending = None
            self._refused += 1
            self._last_refusal = str(exc)
            self.get_logger().warning(
                f"refused preference change {own}: {exc}; still {self._active.describe()}")
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply(self, params: list[Parameter]) -> None:
        if self._pending is None or not any(p.name in OWN for p in params):
            return
        self._active, self._pending = self._pending, None
        self._accepted += 1
        try:
            save_state(self._state_file, self._active)
            self._persist_error = ""
        except OSError as exc:
            self._persist_error = f"cannot save {self._state_file}: {exc}"
            self.get_logger().error(self._persist_error)
        self.get_logger().info(f"preference now {self._active.describe()}")
        self._publish()

    def _sync_parameters(self) -> None:
        """Make the six parameters show the active preference (before callbacks exist)."""
        values = [Parameter(PRESET_KEY, value=self._active.name)]
        values += [Parameter(f, value=float(v)) for f, v in self._active.opm.as_dict().items()]
        self.set_parameters(values)

    # -- outputs ------------------------------------------------------------------------------
    def _publish(self) -> None:
        self._pub_opm.publish(opm_to_msg(self._active.opm))
        self._pub_name.publish(String(data=self._active.name))
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=f"{self.get_name()}: preference",
                                  hardware_id="opm_control")
        if self._persist_error:
            status.level = DiagnosticStatus.WARN
            status.message = f"{self._active.name} (not persisted)"
        else:
            status.level = DiagnosticStatus.OK
            status.message = self._active.name
        kv = [KeyValue(key=f, value=f"{v:g}") for f, v in self._active.opm.as_dict().items()]
        kv += [KeyValue(key="accepted", value=str(self._accepted)),
               KeyValue(key="refused", value=str(self._refused)),
               KeyValue(key="last_refusal", value=self._last_refusal),
               KeyValue(key="state_file", value=str(self._state_file)),
               KeyValue(key="user_presets_file", value=str(self._user_file)),
               KeyValue(key="user_presets", value=", ".join(
                   sorted(set(self._presets) - set(self._builtin)))),
               KeyValue(key="user_presets_errors", value="; ".join(self._user_errors)),
               KeyValue(key="persist_error", value=self._persist_error)]
        status.values = kv
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)


def main(args: list[str] | None = None) -> int:
    return run(PreferenceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
