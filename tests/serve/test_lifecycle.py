"""The service's watchdog decisions, as pure code: no threads, no systemd, no clock."""

from __future__ import annotations

import logging

from omniunet_edge.serve.lifecycle import Watchdog


def test_pings_only_while_inference_completes_and_asks_for_heartbeats():
    dog = Watchdog(period=4.0)  # ping every 1 s, heartbeat after 1 s idle, window 2 s
    assert (dog.ping_every, dog.heartbeat_after, dog.window, dog.tick_s) == (1.0, 1.0, 2.0, 0.25)
    t = dog.tick(10.0, last_completed=10.0, io_alive_at=10.0)
    assert (t.ping, t.heartbeat, t.withheld) == (True, False, False)
    assert not dog.tick(10.5, last_completed=10.0, io_alive_at=10.5).ping  # half a ping interval
    t = dog.tick(11.0, last_completed=10.0, io_alive_at=11.0)
    assert (t.ping, t.heartbeat, t.withheld) == (True, True, False)
    t = dog.tick(12.5, last_completed=10.0, io_alive_at=12.5)  # nothing completed for 2.5 s > window
    assert (t.ping, t.heartbeat, t.withheld, t.age) == (False, True, True, 2.5)
    t = dog.tick(13.0, last_completed=12.9, io_alive_at=13.0)  # the heartbeat completed
    assert (t.ping, t.heartbeat, t.withheld) == (True, False, False)


def test_a_stalled_io_loop_withholds_the_ping_and_each_change_is_logged_once(caplog):
    dog = Watchdog(period=4.0, window=1.0)
    caplog.set_level(logging.INFO, logger="omniunet_edge.serve.lifecycle")
    assert dog.tick(20.0, last_completed=20.0, io_alive_at=20.0).ping
    for now in (22.0, 22.25, 22.5):  # inference completes, but the I/O loop last turned at 20.0
        t = dog.tick(now, last_completed=now, io_alive_at=20.0)
        assert (t.ping, t.withheld) == (False, True) and t.age == now - 20.0 - 0.5
    assert dog.tick(23.0, last_completed=23.0, io_alive_at=23.0).ping
    messages = [r.getMessage() for r in caplog.records]
    assert sum("withholding WATCHDOG=1" in m for m in messages) == 1
    assert sum("WATCHDOG=1 resumes" in m for m in messages) == 1
