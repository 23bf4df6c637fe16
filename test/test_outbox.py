"""ros/outbox.py: a loop posts its publications and never waits for them."""
from __future__ import annotations

import threading
import time

from opm_control.ros.outbox import Outbox


def test_posts_run_in_order_on_the_outbox_thread():
    seen: list[tuple[int, str]] = []
    box = Outbox("t")
    for k in range(20):
        box.post(lambda k: seen.append((k, threading.current_thread().name)), k)
    box.close()
    assert [k for k, _ in seen] == list(range(20))
    assert {name for _, name in seen} == {"t"}
    assert box.report()["outbox_posted"] == 20 and box.dropped == 0


def test_a_stalled_publish_holds_the_thread_not_the_poster():
    release, stuck = threading.Event(), threading.Event()
    done: list[int] = []
    box = Outbox("t", depth=4)

    def stalled():                               # a publish stuck in DDS
        stuck.set()
        release.wait(5.0)
    box.post(stalled)
    assert stuck.wait(2.0)
    t0 = time.monotonic()
    for k in range(10):
        box.post(done.append, k)
    posting = time.monotonic() - t0
    assert posting < 0.05, posting               # the loop went on at once
    time.sleep(0.2)
    release.set()
    box.close()
    # only the newest depth posts were kept: the older samples are superseded and counted
    assert done == [6, 7, 8, 9]
    assert box.dropped == 6
    assert box.report()["outbox_longest_ms"] >= 150.0


def test_a_failing_publish_is_reported_and_the_next_ones_run():
    errors: list[Exception] = []
    done: list[int] = []
    box = Outbox("t", on_error=errors.append)

    def fail():
        raise RuntimeError("context invalid")
    box.post(fail)
    box.post(done.append, 1)
    box.close()
    assert done == [1]
    assert len(errors) == 1 and "context invalid" in str(errors[0])
