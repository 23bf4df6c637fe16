"""Smoke test against a real SocketCAN interface (vcan0), run by `make test-vcan`.

There, it runs inside the qemu VM of .ci/vcan/ (or natively on a host that has vcan0 up): two
python-can socketcan buses on vcan0 exchange frames at 100 Hz for about 2 s in both directions,
and every frame must arrive, once, in order, intact. It also checks that rclpy imports and that a
publisher and a subscription in this process talk over DDS on loopback, as the nodes will.

Where there is no vcan0 (the host's plain `make test`) the module is skipped; where the harness
runs it (VCAN_REQUIRED=1, set by .ci/vcan/run.sh) a missing vcan0 is an error, not a skip.
"""
from __future__ import annotations

import os
import socket
import struct
import threading
import time

import pytest

from vcan_env import IFACE, require_vcan  # noqa: E402  (test/vcan, on sys.path)

RATE_HZ = 100
N_FRAMES = 200  # 2 s at 100 Hz
ID_A_TO_B = 0x123  # standard 11-bit identifier
ID_B_TO_A = 0x18FF1234  # extended 29-bit identifier

require_vcan()

import can  # noqa: E402  (only where vcan0 exists)


def _bus(rx_id: int, extended: bool) -> can.BusABC:
    mask = 0x1FFFFFFF if extended else 0x7FF
    return can.Bus(interface="socketcan", channel=IFACE, receive_own_messages=False,
                   can_filters=[{"can_id": rx_id, "can_mask": mask, "extended": extended}])


def _payload(seq: int) -> bytes:
    return struct.pack("<IHH", seq, (seq * 7919) & 0xFFFF, 0xCAFE)


def _receive(bus: can.BusABC, out: list, n: int, deadline: float) -> None:
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.2)
        if msg is not None:
            out.append(msg)


def test_two_buses_100hz_both_ways_no_loss_in_order():
    with _bus(ID_A_TO_B, False) as bus_b, _bus(ID_B_TO_A, True) as bus_a:
        got_b: list[can.Message] = []  # what B received from A
        got_a: list[can.Message] = []  # what A received from B
        deadline = time.monotonic() + N_FRAMES / RATE_HZ + 30.0
        receivers = [threading.Thread(target=_receive, args=(bus, out, N_FRAMES, deadline))
                     for bus, out in ((bus_b, got_b), (bus_a, got_a))]
        for t in receivers:
            t.start()

        period = 1.0 / RATE_HZ
        start = time.monotonic()
        for seq in range(N_FRAMES):
            bus_a.send(can.Message(arbitration_id=ID_A_TO_B, is_extended_id=False,
                                   data=_payload(seq)))
            bus_b.send(can.Message(arbitration_id=ID_B_TO_A, is_extended_id=True,
                                   data=_payload(seq)))
            pause = start + (seq + 1) * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        send_s = time.monotonic() - start
        for t in receivers:
            t.join()

        # A bus with a filter on the other direction's identifier sees nothing of its own.
        for name, got, want_id, ext in (("A->B", got_b, ID_A_TO_B, False),
                                        ("B->A", got_a, ID_B_TO_A, True)):
            assert len(got) == N_FRAMES, f"{name}: {len(got)} of {N_FRAMES} frames arrived"
            assert all(m.arbitration_id == want_id and m.is_extended_id == ext for m in got)
            seqs = [struct.unpack("<IHH", bytes(m.data))[0] for m in got]
            assert seqs == list(range(N_FRAMES)), f"{name}: frames lost, repeated or reordered"
            assert [bytes(m.data) for m in got] == [_payload(s) for s in range(N_FRAMES)]
            stamps = [m.timestamp for m in got]
            assert stamps == sorted(stamps), f"{name}: receive timestamps go backwards"
            # paced at 100 Hz, not sent in one burst
            assert stamps[-1] - stamps[0] >= 0.8 * (N_FRAMES - 1) * period, name
        print(f"{N_FRAMES} frames each way at {RATE_HZ} Hz on {IFACE} in {send_s:.2f} s")


def test_rclpy_pub_sub_on_loopback():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("vcan_smoke", context=ctx)
        got: list[str] = []
        node.create_subscription(String, "vcan_smoke", lambda m: got.append(m.data), 10)
        pub = node.create_publisher(String, "vcan_smoke", 10)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        deadline = time.monotonic() + 60.0
        while not got and time.monotonic() < deadline:
            pub.publish(String(data="hello over DDS"))
            executor.spin_once(timeout_sec=0.2)
        assert got and got[0] == "hello over DDS", "no message over DDS within 60 s"
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
