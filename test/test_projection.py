import numpy as np
import pytest

from opm_control.planning.projection import project


def test_straight_and_offset():
    s = np.arange(0.0, 11.0)
    x, y = s.copy(), np.zeros_like(s)
    assert project(s, x, y, 3.4, 0.5) == pytest.approx((3.4, 0.5))
    assert project(s, x, y, -2.0, 0.0) == pytest.approx((0.0, 2.0))
    assert project(s, x, y, 12.0, 0.0) == pytest.approx((10.0, 2.0))


def test_closed_square_uses_closing_segment():
    x = np.array([0.0, 10.0, 10.0, 0.0])
    y = np.array([0.0, 0.0, 10.0, 10.0])
    s = np.array([0.0, 10.0, 20.0, 30.0])
    s_at, d = project(s, x, y, -0.5, 5.0, closed=True, length=40.0)
    assert s_at == pytest.approx(35.0) and d == pytest.approx(0.5)
    assert project(s, x, y, 0.0, 0.2, closed=True)[0] == pytest.approx(39.8)


def test_needs_two_samples():
    with pytest.raises(ValueError):
        project([0.0], [0.0], [0.0], 1.0, 1.0)
