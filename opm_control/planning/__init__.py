"""Velocity planning core (no rclpy): routes and their smoothing, the minimum-time velocity
NLP under an OPM (casadi + IPOPT), and an independent checker of planned profiles.

    from opm_control.opm import preset
    from opm_control.planning import Route, VelocityPlanner, PlannerConfig
    route = Route.from_csv("config/routes/urban_block.csv", closed=True)
    profile = VelocityPlanner(PlannerConfig()).plan(route, preset("cautious"))

See docs/planner.md.
"""
from .errors import PlanningError
from .route import Route, load_route_csv

__all__ = ["PlanningError", "Route", "load_route_csv", "VelocityPlanner", "PlannerConfig",
           "Profile"]


def __getattr__(name):  # the planner (and casadi) only when asked for
    if name in ("VelocityPlanner", "PlannerConfig", "Profile"):
        from . import velocity
        return getattr(velocity, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
