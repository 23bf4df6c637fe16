"""CAN bridge core (no rclpy): DBC codec, counters and checksums, receive checks, safety layer.

    from opm_control.can import Codec, Frame, Kind, RxMonitor, SafetyLayer, ControlCommand
    from opm_control.can import CanBridge, VehicleFeedback

See docs/can.md.
"""
from .bridge import BridgeStep, CanBridge, FeedbackAggregator
from .checksum import CounterGen, counter_step, crc8_j1850, frame_checksum, next_counter, nibble_sum
from .codec import Codec, from_can_message, to_can_message
from .config import CanConfig, ConfigError, SafetyConfig, load_can_config, parse_can_config
from .records import (COMMAND_KINDS, FEEDBACK_KINDS, BrakeStatus, Decoded, DecodeError,
                      DecodeErrorReason, DecodeResult, Frame, ImuFeedback, Kind,
                      LongitudinalCommand, MdpsStatus, SteeringAngle, SteeringCommand,
                      ThrottleStatus, WheelSpeeds)
from .rx import RxChecker, RxEvent, RxMonitor, RxVerdict
from .safety import (ControlCommand, PedalMap, Reason, SafetyLayer, SafetyOutput, SafetyState,
                     VehicleFeedback, Violation)

__all__ = [
    "BridgeStep", "CanBridge", "FeedbackAggregator", "CounterGen", "counter_step", "crc8_j1850",
    "frame_checksum", "next_counter", "nibble_sum", "Codec", "from_can_message", "to_can_message",
    "CanConfig", "ConfigError", "SafetyConfig", "load_can_config", "parse_can_config",
    "COMMAND_KINDS", "FEEDBACK_KINDS", "BrakeStatus", "Decoded", "DecodeError",
    "DecodeErrorReason", "DecodeResult", "Frame", "ImuFeedback", "Kind", "LongitudinalCommand",
    "MdpsStatus", "SteeringAngle", "SteeringCommand", "ThrottleStatus", "WheelSpeeds",
    "RxChecker", "RxEvent", "RxMonitor", "RxVerdict", "ControlCommand", "PedalMap", "Reason",
    "SafetyLayer", "SafetyOutput", "SafetyState", "VehicleFeedback", "Violation",
]
