"""Whether this machine has a usable vcan0, for the modules of test/vcan (not a test)."""
from __future__ import annotations

import os
import socket

import pytest

IFACE = os.environ.get("VCAN_IFACE", "vcan0")


def vcan_missing() -> str | None:
    """Why vcan tests cannot run here, or None if they can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    if not os.path.exists(f"/sys/class/net/{IFACE}"):
        return f"no {IFACE} on this machine (make test-vcan boots a VM that has one)"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((IFACE,))
    except OSError as exc:
        return f"cannot bind a CAN_RAW socket to {IFACE}: {exc}"
    return None


def require_vcan() -> None:
    """Skip the calling module where there is no vcan0; where the harness runs it
    (VCAN_REQUIRED=1, set by .ci/vcan/run.sh) a missing vcan0 is an error, not a skip."""
    missing = vcan_missing()
    if missing is None:
        return
    if os.environ.get("VCAN_REQUIRED") == "1":
        pytest.fail(f"run by the vcan harness, but {missing}", pytrace=False)
    pytest.skip(missing, allow_module_level=True)
