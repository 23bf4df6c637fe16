"""Controller and estimator core (no rclpy): lateral LQR with curvature preview, longitudinal
speed tracking with lag-compensating feed-forward, the controlled stop, the filterpy state
estimator, the trajectory reference, and an in-process closed-loop runner. See
docs/controller.md.

    from opm_control.control import Controller, ControllerConfig, StateEstimator, Reference
    from opm_control.control.sim import simulate, SimOptions
"""
from .config import ControllerConfig, ControllerConfigError
from .controller import ControlOutput, Controller, Mode
from .estimator import EstimatorConfig, StateEstimate, StateEstimator
from .lateral import BicycleParams, LateralConfig, LateralController, steady_cornering
from .longitudinal import LongitudinalConfig, LongitudinalController, StopLaw
from .reference import PlanClock, Projection, Reference

__all__ = [
    "ControllerConfig", "ControllerConfigError", "ControlOutput", "Controller", "Mode",
    "EstimatorConfig", "StateEstimate", "StateEstimator", "BicycleParams", "LateralConfig",
    "LateralController", "steady_cornering", "LongitudinalConfig", "LongitudinalController",
    "StopLaw", "PlanClock", "Projection", "Reference",
]
