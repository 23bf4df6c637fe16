"""Typed CAN records: what the codec encodes and decodes, in SI units, independent of the DBC.

Conventions (ISO 8855): x forward, y left, z up; angles, yaw rates and torques positive to
the left (counter-clockwise seen from above / from the driver). Steering angles are road-wheel
angles in rad; the codec converts to and from the steering wheel with the configured ratio.
Pedal and actuator positions are fractions 0..1. No rclpy, no python-can.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import ClassVar, Union


class Kind(str, Enum):
    """The logical messages the bridge and the mock vehicle exchange (keys of can.yaml)."""
    STEERING_COMMAND = "steering_command"
    LONGITUDINAL_COMMAND = "longitudinal_command"
    STEERING_ANGLE = "steering_angle"
    WHEEL_SPEEDS = "wheel_speeds"
    IMU = "imu"
    MDPS = "mdps"
    THROTTLE_STATUS = "throttle_status"
    BRAKE_STATUS = "brake_status"

    def __str__(self) -> str:  # so f"{kind}" reads as the yaml key
        return self.value


COMMAND_KINDS: tuple[Kind, ...] = (Kind.STEERING_COMMAND, Kind.LONGITUDINAL_COMMAND)
FEEDBACK_KINDS: tuple[Kind, ...] = (Kind.STEERING_ANGLE, Kind.WHEEL_SPEEDS, Kind.IMU, Kind.MDPS,
                                    Kind.THROTTLE_STATUS, Kind.BRAKE_STATUS)


@dataclass(frozen=True)
class Frame:
    """One classic CAN frame, independent of python-can (see codec.to_can_message)."""
    arbitration_id: int
    data: bytes
    timestamp: float = 0.0
    is_extended_id: bool = False


# -- commands (bridge -> vehicle) ---------------------------------------------------------------
@dataclass(frozen=True)
class SteeringCommand:
    KIND: ClassVar[Kind] = Kind.STEERING_COMMAND
    road_wheel_angle: float          # rad, positive = left
    enable: bool                     # MDPS angle control requested


@dataclass(frozen=True)
class LongitudinalCommand:
    KIND: ClassVar[Kind] = Kind.LONGITUDINAL_COMMAND
    throttle: float                  # 0..1
    brake: float                     # 0..1
    accel: float = 0.0               # m/s^2 the pedals are expected to give (informational)
    enable: bool = False
    stop_request: bool = False       # controlled stop in progress


# -- feedback (vehicle -> bridge) ---------------------------------------------------------------
@dataclass(frozen=True)
class SteeringAngle:
    KIND: ClassVar[Kind] = Kind.STEERING_ANGLE
    road_wheel_angle: float          # rad, positive = left
    road_wheel_rate: float = 0.0     # rad/s, magnitude (the SAS sends |rate|)
    valid: bool = True


@dataclass(frozen=True)
class WheelSpeeds:
    KIND: ClassVar[Kind] = Kind.WHEEL_SPEEDS
    fl: float                        # m/s, >= 0 (no direction on the bus)
    fr: float
    rl: float
    rr: float

    @property
    def mean(self) -> float:
        """Vehicle speed estimate: mean of the four wheels, m/s."""
        return 0.25 * (self.fl + self.fr + self.rl + self.rr)


@dataclass(frozen=True)
class ImuFeedback:
    KIND: ClassVar[Kind] = Kind.IMU
    a_x: float                       # m/s^2, body x
    a_y: float                       # m/s^2, body y
    yaw_rate: float                  # rad/s
    a_x_valid: bool = True
    a_y_valid: bool = True
    yaw_rate_valid: bool = True
    brake_pressure: float = 0.0      # Pa (master cylinder)

    @property
    def valid(self) -> bool:
        return self.a_x_valid and self.a_y_valid and self.yaw_rate_valid


@dataclass(frozen=True)
class MdpsStatus:
    KIND: ClassVar[Kind] = Kind.MDPS
    driver_torque: float             # Nm on the column, positive = left
    fault: bool
    active: bool                     # angle control active
    unavailable: bool = False
    driver_override: bool = False    # the MDPS's own override flag
    output_torque: float = 0.0       # Nm, motor


@dataclass(frozen=True)
class ThrottleStatus:
    KIND: ClassVar[Kind] = Kind.THROTTLE_STATUS
    throttle: float                  # 0..1, actuator position achieved
    driver_pedal: float = 0.0        # 0..1, driver's accelerator pedal
    driver_pressed: bool = False


@dataclass(frozen=True)
class BrakeStatus:
    KIND: ClassVar[Kind] = Kind.BRAKE_STATUS
    brake: float                     # 0..1, actuator position achieved
    driver_braking: bool
    standstill: bool = False
    brake_light: bool = False
    fault: bool = False


Record = Union[SteeringCommand, LongitudinalCommand, SteeringAngle, WheelSpeeds, ImuFeedback,
               MdpsStatus, ThrottleStatus, BrakeStatus]

RECORD_TYPES: dict[Kind, type] = {cls.KIND: cls for cls in (
    SteeringCommand, LongitudinalCommand, SteeringAngle, WheelSpeeds, ImuFeedback, MdpsStatus,
    ThrottleStatus, BrakeStatus)}


class DecodeErrorReason(str, Enum):
    UNKNOWN_ID = "unknown_id"            # not a message of the mapping (not an error of a message)
    WRONG_LENGTH = "wrong_length"        # DLC differs from the DBC's
    BAD_CHECKSUM = "bad_checksum"
    SIGNAL_ERROR = "signal_error"        # the DBC library could not decode the data
    INVALID_INPUT = "invalid_input"      # data not bytes-like, id not an int, ...

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Decoded:
    """A frame that decoded and passed its checksum."""
    kind: Kind
    name: str                        # DBC message name
    arbitration_id: int
    timestamp: float
    counter: int
    record: Record
    ok: ClassVar[bool] = True


@dataclass(frozen=True)
class DecodeError:
    """Why a frame was not decoded. ``kind``/``name`` are set when the id is known;
    ``counter`` when it could be read (a bad checksum)."""
    reason: DecodeErrorReason
    arbitration_id: int
    timestamp: float
    kind: Kind | None = None
    name: str | None = None
    counter: int | None = None
    detail: str = ""
    ok: ClassVar[bool] = False


DecodeResult = Union[Decoded, DecodeError]
