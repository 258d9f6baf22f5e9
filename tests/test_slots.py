"""Trajectory slots (controller.service.slots): a trajectory's points and spline reach
the core through shared memory, not the channel. The file is shared (what one side
writes the other reads, without a copy), a request that does not match its slot is
refused without touching the reference, and the front-end never writes the slot the
core plays. The last test runs the real channel and a core Service under the virtual
clock, as the front-end would drive it."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zmq

from controller.loop.trajectory import Buffered, spline_coefficients
from controller.service import channel as C
from controller.service import protocol as P
from controller.service.slots import FLIGHT_EXPIRE_S, NAME, SlotBook, SlotError, TrajectorySlots

try:
    from tests.service_fixtures import Harness
except ImportError:  # pragma: no cover
    from service_fixtures import Harness


def _points(n, x0=0.0, amp=1e-6):
    return x0 + amp * np.sin(np.linspace(0.0, np.pi, n)) ** 2


def test_what_the_front_end_writes_the_core_reads_in_place(tmp_path):
    core = TrajectorySlots.create(tmp_path, 1000)
    front = TrajectorySlots.open(tmp_path)
    assert front.capacity == 1000
    pts = _points(500)
    c = spline_coefficients(pts)[1:]
    tag = front.write(1, pts, c, 4e-4)
    got, (c1, c2, c3) = core.view(1, tag, 500, 4e-4)
    assert got.format == "d" and len(got) == 500 and len(c1) == 499
    assert np.array_equal(np.asarray(got), pts)
    for row, want in zip((c1, c2, c3), c):
        assert np.array_equal(np.asarray(row), want)
    # the same memory, not a copy: a write by the front-end is seen through the view
    np.frombuffer(front._mm, dtype=np.float64, count=1, offset=8 * (4 + front.stride + 4))[0] = 7.0
    assert got[0] == 7.0
    # the file is the owner's only
    assert (tmp_path / NAME).stat().st_mode & 0o777 == 0o600


def test_a_request_that_does_not_match_its_slot_is_refused(tmp_path):
    s = TrajectorySlots.create(tmp_path, 100)
    pts = _points(50)
    c = spline_coefficients(pts)[1:]
    tag = s.write(0, pts, c, 1e-3)
    s.view(0, tag, 50, 1e-3)                                   # matches
    for slot, t, n, dt, what in ((0, tag + 1, 50, 1e-3, "tag"), (0, tag, 49, 1e-3, "points"),
                                 (0, tag, 50, 2e-3, "dt"), (1, tag, 50, 1e-3, "tag 0"),
                                 (2, tag, 50, 1e-3, "slots 0..1"), ("0", tag, 50, 1e-3, "slots 0..1")):
        with pytest.raises(SlotError, match=what):
            s.view(slot, t, n, dt)
    # rewritten: the old request no longer matches (a new random tag)
    tag2 = s.write(0, pts, c, 1e-3)
    assert tag2 != tag
    with pytest.raises(SlotError):
        s.view(0, tag, 50, 1e-3)
    with pytest.raises(SlotError, match="do not fit"):
        s.write(0, _points(101), spline_coefficients(_points(101))[1:], 1e-3)


def test_open_refuses_what_is_not_a_slots_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        TrajectorySlots.open(tmp_path)
    (tmp_path / NAME).write_bytes(b"\0" * 64)
    with pytest.raises(SlotError, match="not a trajectory-slots file"):
        TrajectorySlots.open(tmp_path)
    with pytest.raises(FileExistsError):                       # never takes over someone's file
        TrajectorySlots.create(tmp_path, 10)


def test_the_front_end_never_writes_the_slot_the_core_plays():
    b = SlotBook()
    assert b.free_slot(0.0) == 0                               # the core plays none yet
    b.sent(0, 11, 0.0)
    assert b.free_slot(0.1) is None                            # one upload with the core at a time
    b.from_status({"slots": {"playing": -1, "tag_seen": 5}})   # a status from before it ran
    assert b.free_slot(0.2) is None
    b.from_status({"slots": {"playing": 0, "tag_seen": 11}})   # the reply's status: the core plays 0
    assert b.free_slot(0.3) == 1
    b.sent(1, 12, 0.3)
    b.from_status({"slots": {"playing": 0, "tag_seen": 12}})   # refused (say wrong_state): 0 still plays
    assert b.free_slot(0.4) == 1
    b.sent(1, 13, 0.4)
    b.from_status({"slots": {"playing": 1, "tag_seen": 13}})
    assert b.free_slot(0.5) == 0
    # an upload whose reply and statuses were all lost: given up after FLIGHT_EXPIRE_S,
    # and then only if the core does not play that slot
    b.sent(0, 14, 1.0)
    assert b.free_slot(1.0 + FLIGHT_EXPIRE_S - 1) is None
    b.from_status({"slots": {"playing": 0, "tag_seen": 13}})
    assert b.free_slot(1.0 + FLIGHT_EXPIRE_S + 1) is None
    b.from_status({"slots": {"playing": 1, "tag_seen": 13}})
    assert b.free_slot(1.0 + FLIGHT_EXPIRE_S + 1) == 0


def _roundtrip(front, core_svc, fid, body, timeout_s=10.0):
    """Send one request as the front-end does, run core ticks until it answers."""
    assert front.send_request(fid, body)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if core_svc.channel.pull.poll(10):
            break
    core_svc.run_ticks(2)
    assert front.pull.poll(int(timeout_s * 1000))
    frames = front.pull.recv_multipart()
    while frames[0] != C.K_REP:                                 # tlm, status, events, logs first
        assert front.pull.poll(int(timeout_s * 1000))
        frames = front.pull.recv_multipart()
    assert frames[1] == fid
    return P.unpack(frames[2]), P.unpack(frames[3])


def test_the_core_plays_a_slot_in_place_and_refuses_a_stale_request(tmp_path):
    d = C.private_dir(str(tmp_path))
    ch = C.CoreChannel(d, trajectory_points_max=2000)
    ctx = zmq.Context()
    front = C.FrontChannel(d, ctx)
    h = Harness()
    svc = h.svc
    svc.channel = ch
    try:
        h.ticks(10)
        h.cmd("enable")
        h.ticks(10)
        x = svc.loop.x_m
        pts = _points(1500, x, 2e-6)
        coeffs = spline_coefficients(pts)[1:]
        slots = front.slots()
        tag = slots.write(0, pts, coeffs, 4e-4)
        args = {"dt": 4e-4, "slot": 0, "tag": tag, "n": 1500}
        rep, st = _roundtrip(front, svc, b"f1", {"cmd": "trajectory", "id": 1, "args": args})
        assert rep["ok"], rep
        assert st["slots"] == {"playing": 0, "tag_seen": tag}
        seg = svc.reference.segment
        assert isinstance(seg, Buffered) and seg.points.obj is ch.slots._mm   # played in place, no copy
        # the reference passes through the points on the loop's ticks
        t0 = rep["result"]["t0"]
        h.ticks(1200)
        tr = h.trace()
        k = tr["k"].astype(int)
        j = np.round((k * svc.period_s - t0) / 4e-4).astype(int)
        inside = (j > 0) & (j < 1499)
        assert inside.sum() > 500
        assert np.max(np.abs(tr["xr"][inside] - pts[j[inside]])) < 1e-12
        # a request of an earlier front-end (tag no longer in the slot): refused, the reference unchanged
        slots.write(1, pts, coeffs, 4e-4)
        stale = {"dt": 4e-4, "slot": 1, "tag": tag, "n": 1500}
        rep2, st2 = _roundtrip(front, svc, b"f2", {"cmd": "trajectory", "id": 2, "args": stale})
        assert not rep2["ok"] and rep2["error"]["code"] == P.INTERNAL
        assert "earlier front-end" in rep2["error"]["message"]
        assert svc.reference.segment is seg and st2["slots"]["playing"] == 0
    finally:
        svc.channel = None
        front.close()
        ctx.term()
        ch.close(0)


def test_stale_runtime_dirs_are_those_of_launchers_gone_never_of_running_ones(tmp_path):
    """remove_stale_dirs(): a mark names one process by pid and start time, so a later
    process that got the same pid does not keep a dead launcher's directory, and a
    running launcher's directory is never removed."""
    import subprocess
    import sys
    from controller.service import channel as C
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        def marked(name, text):
            d = tmp_path / name
            d.mkdir()
            (d / C.OWNER_NAME).write_text(text)
            (d / "core-in").write_bytes(b"")
            return d
        running = marked("nctf-running", f"{live.pid} {C._start_time(live.pid)}\n")
        reused = marked("nctf-reused", f"{live.pid} 1\n")           # same pid, another process
        gone = marked("nctf-gone", "999999999 5\n")
        garbled = marked("nctf-garbled", "not a pid\n")             # not ours to judge: left
        mine = C.private_dir(str(tmp_path), owner=True)
        removed = C.remove_stale_dirs(tmp_path)
        assert sorted(removed) == sorted([str(reused), str(gone)])
        assert running.exists() and garbled.exists() and mine.exists()
        assert not reused.exists() and not gone.exists()
    finally:
        live.kill()
        live.wait()
    assert C.remove_stale_dirs(tmp_path) == [str(running)]            # its launcher is gone now
