"""Mock vehicle core (no rclpy): vehicle model, actuators, sensors, and the CAN-side glue.

    from opm_control.vehicle import VehicleParams, VehicleModel, ActuatorCommand, LongitudinalMap
    from opm_control.vehicle import SensorSuite, MockVehicle

See docs/vehicle.md.
"""
from .model import ActuatorCommand, LongitudinalMap, VehicleModel, VehicleState
from .params import VehicleConfigError, VehicleParams
from .sensors import (Gnss, Imu, ImuReading, PoseReading, SensorSuite, SteeringAngleSensor,
                      SteeringReading, WheelSpeedReading, WheelSpeedSensor, quantise, wheel_speeds)
from .mock import DriverInput, Faults, MockVehicle

__all__ = [
    "ActuatorCommand", "LongitudinalMap", "VehicleModel", "VehicleState", "VehicleConfigError",
    "VehicleParams", "Gnss", "Imu", "ImuReading", "PoseReading", "SensorSuite",
    "SteeringAngleSensor", "SteeringReading", "WheelSpeedReading", "WheelSpeedSensor", "quantise",
    "wheel_speeds", "DriverInput", "Faults", "MockVehicle",
]
