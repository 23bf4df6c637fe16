"""/vehicle/pedals: the actual pedal positions as a JointState and back (ros/convert.py)."""
import math

import pytest
from sensor_msgs.msg import JointState

from opm_control.ros.convert import (PEDAL_JOINTS, pedals_from_msg, pedals_msg, time_from_msg,
                                     time_msg)


def test_round_trip():
    stamp = time_msg(12.345)
    msg = pedals_msg(0.3125, 0.07, stamp)
    assert list(msg.name) == list(PEDAL_JOINTS) == ["throttle", "brake"]
    t, throttle, brake = pedals_from_msg(msg)
    assert t == pytest.approx(time_from_msg(stamp)) and t == pytest.approx(12.345)
    assert (throttle, brake) == (0.3125, 0.07)


@pytest.mark.parametrize("throttle,brake", [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)])
def test_the_ends_of_the_range_are_taken(throttle, brake):
    assert pedals_from_msg(pedals_msg(throttle, brake, time_msg(1.0)))[1:] == (throttle, brake)


def test_joints_in_any_order():
    msg = JointState(name=["brake", "throttle"], position=[0.2, 0.0])
    assert pedals_from_msg(msg)[1:] == (0.0, 0.2)


def _msg(names, positions):
    msg = JointState()
    msg.header.stamp = time_msg(3.0)
    msg.name, msg.position = list(names), [float(p) for p in positions]
    return msg


@pytest.mark.parametrize("names,positions,reason", [
    (["throttle"], [0.1], "missing joints ['brake']"),
    (["brake"], [0.1], "missing joints ['throttle']"),
    ([], [], "missing joints ['throttle', 'brake']"),
    (["steering_angle", "brake"], [0.0, 0.1], "missing joints ['throttle']"),
    (["throttle", "brake"], [0.1], "2 names but 1 positions"),
    (["throttle", "brake"], [math.nan, 0.0], "throttle is not finite"),
    (["throttle", "brake"], [0.0, math.inf], "brake is not finite"),
    (["throttle", "brake"], [1.2, 0.0], "throttle 1.2 outside [0, 1]"),
    (["throttle", "brake"], [0.0, -0.01], "brake -0.01 outside [0, 1]"),
])
def test_malformed_is_refused_with_the_reason(names, positions, reason):
    with pytest.raises(ValueError) as err:
        pedals_from_msg(_msg(names, positions))
    assert reason in str(err.value), str(err.value)
