"""Every conversion between a ROS message and a core type lives here (docs/architecture.md)."""
from __future__ import annotations

from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from ..opm import FIELDS, OPM

#: Label of the single dimension of an OPM message: names the values and their order.
OPM_LABEL = "opm:" + ",".join(FIELDS)


def opm_to_msg(opm: OPM) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=OPM_LABEL, size=len(FIELDS), stride=len(FIELDS))]
    msg.layout.data_offset = 0
    msg.data = [float(v) for v in opm.as_tuple()]
    return msg


def opm_from_msg(msg: Float64MultiArray) -> OPM:
    """The OPM in a message from opm_to_msg; raises ValueError (OPMError for bad values) if the
    layout is not the OPM layout, so a wrong publisher is caught, not misread."""
    dims = list(msg.layout.dim)
    if len(dims) != 1 or dims[0].label != OPM_LABEL or dims[0].size != len(FIELDS):
        raise ValueError(f"not an OPM message: layout {[(d.label, d.size) for d in dims]}, "
                         f"expected [({OPM_LABEL!r}, {len(FIELDS)})]")
    data = list(msg.data)[msg.layout.data_offset:]
    return OPM.from_sequence(data)


def string_msg(text: str) -> String:
    return String(data=text)
