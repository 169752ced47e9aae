"""Helpers for tests and demos that run the bridge against ``peer.Px4Peer`` on loopback."""
from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager

import torch

log = logging.getLogger(__name__)


@contextmanager
def linked(peer, port: int, timeout: float = 5.0):
    """A connected ``MavLink`` to a started ``peer`` listening for it on ``port``; closes the
    link and stops the peer on exit, whatever happened inside."""
    from .link import MavLink
    link = MavLink(f"udpin:127.0.0.1:{port}")
    try:
        link.connect(timeout)
        yield link
    finally:
        link.close()
        peer.stop()


def peer_clock_rates(link, seconds: float, timeout: float = 120.0) -> dict:
    """Messages per second *of the peer's own clock*, by type, over at least ``seconds`` of it.

    A loaded machine slows the peer down (its clock falls behind wall time when it cannot
    keep up, as a lockstep SITL's does), so counts over the bridge's clock measure the
    machine, not the peer. Here the window is bounded by two GPS_GLOBAL_ORIGIN messages the
    link asks for (REQUEST_MESSAGE), which carry the peer's time (``time_usec``): the peer
    sends in order on one socket, loopback keeps the order, and the link counts in order, so
    the counts taken as each marker arrives differ by exactly what the peer sent between
    those two instants. The markers themselves (their GPS_GLOBAL_ORIGIN and COMMAND_ACK) are
    not counted. ``timeout``: wall-clock bound of the whole measurement (a failure bound only)."""
    from .link import M, LinkTimeout

    last_gps, marks = [None], []

    def on(msg):  # on the link's receive thread, which alone updates the counts: a consistent snapshot
        if msg.get_type() == "GPS_GLOBAL_ORIGIN":
            last_gps[0] = (msg.time_usec * 1e-6, dict(link.counts))
        elif msg.get_type() == "COMMAND_ACK" and msg.command == M.MAV_CMD_REQUEST_MESSAGE:
            marks.append(last_gps[0])  # the peer sends the message asked for, then its ack

    def mark():
        n = len(marks)
        link.request_message("GPS_GLOBAL_ORIGIN", timeout=10.0, retries=2)
        link.wait_for(lambda: len(marks) > n, 10.0, "the REQUEST_MESSAGE marker")
        return len(marks) - 1

    t_end = time.monotonic() + timeout
    link.add_listener(on)
    try:
        first = mark()
        while True:
            link.clock.sleep(seconds - (marks[-1][0] - marks[first][0]))
            last = mark()
            if marks[last][0] - marks[first][0] >= seconds:
                break
            if time.monotonic() > t_end:
                raise LinkTimeout(f"the peer's clock did not advance {seconds} s in {timeout} s of wall time")
    finally:
        link.remove_listener(on)
    (t0, c0), (t1, c1) = marks[first], marks[last]
    extra = last - first  # markers inside the window: GPS_GLOBAL_ORIGIN first+1..last, acks first..last-1
    counts = {k: v - c0.get(k, 0) - (extra if k in ("GPS_GLOBAL_ORIGIN", "COMMAND_ACK") else 0)
              for k, v in c1.items()}
    return {k: n / (t1 - t0) for k, n in counts.items() if n > 0}


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def peer_process(*args: str, stderr=subprocess.PIPE) -> tuple:
    """``(port, Popen)``: ``python -m px4_bridge.peer`` in its own process (own GIL and CPU,
    like PX4), sending to a free UDP ``port`` on 127.0.0.1; ``args`` are more peer options."""
    port = free_udp_port()
    cmd = [sys.executable, "-m", "px4_bridge.peer", "--remote-port", str(port), "--local-port", str(free_udp_port()),
           *args]
    return port, subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr, text=True)


def stop_process(proc, timeout: float = 5.0):
    """Terminate ``proc``, then kill it if it does not exit within ``timeout`` s."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def calibrated_time_scale(control_hz: float = 100.0, peer_hz: float = 125.0, duty: float = 0.3,
                          lo: float = 0.2, hi: float = None) -> float:
    """The fastest time scale (vehicle s per wall s, in [lo, hi]) at which both the bridge's
    controller and the peer's physics need at most ``duty`` of a CPU each, measured now.

    A shared or slow machine then runs a closed-loop flight in slow motion (both sides on
    the same scale, so it is the same flight) instead of missing its deadlines. ``hi``
    defaults to 1 (``PX4_TEST_MAX_TIME_SCALE`` raises it): faster than real time is only
    consistent where the Python loop keeps up, which a busy 2-core machine did not (at 2×,
    a third of the ticks were late and the flight diverged). ``PX4_TEST_TIME_SCALE`` fixes it."""
    env = os.environ.get("PX4_TEST_TIME_SCALE")
    if env:
        return float(env)
    hi = float(os.environ.get("PX4_TEST_MAX_TIME_SCALE", 1.0)) if hi is None else hi
    from metatune_torch.artefact import Artefact
    from metatune_torch.evaluation.plant import EvalPlant, PlantParams
    from metatune_torch.gains import DEFAULT_GAINS
    from metatune_torch.online import OnlineController
    from metatune_torch.vehicles import SIH_QUADX

    art = Artefact(mode="calibration", vehicle=SIH_QUADX, dt=1.0 / control_hz, gains=torch.tensor(DEFAULT_GAINS))
    ctl = OnlineController(art, 1)
    x = torch.zeros(1, 18, dtype=torch.float64)
    x[0, 2], x[0, 6], x[0, 10], x[0, 14] = -1.0, 1.0, 1.0, 1.0
    y = torch.cat((x[:, 0:3], x[:, 6:15], x[:, 15:18]), -1)
    r = torch.zeros(1, 25, dtype=torch.float64)
    r[0, 2], r[0, 16], r[0, 20], r[0, 24] = -1.0, 1.0, 1.0, 1.0
    plant = EvalPlant(SIH_QUADX, PlantParams(physics_dt=1.0 / peer_hz, latency=0.008), 1)
    plant.reset(x)
    u = torch.tensor([[SIH_QUADX.hover_thrust, 0.0, 0.0, 0.0]], dtype=torch.float64)
    d, n = torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 9, dtype=torch.float64)
    with torch.no_grad():
        for _ in range(5):
            ctl.step(y, r)
        t0 = time.perf_counter()
        for _ in range(40):
            ctl.step(y, r)
        c_ctl = (time.perf_counter() - t0) / 40
        t0 = time.perf_counter()
        for _ in range(40):
            plant.step(u, d, 1.0 / peer_hz)
            plant.measure(n)
        c_peer = (time.perf_counter() - t0) / 40
    load = max(c_ctl * control_hz, c_peer * peer_hz)
    scale = max(lo, min(hi, duty / load))
    log.info("time scale %.2f (controller %.2f ms, peer tick %.2f ms per tick)", scale, c_ctl * 1e3, c_peer * 1e3)
    return scale


def peer_and_link(decode: str = "used", **peer_kw):
    """A started in-process :class:`~px4_bridge.peer.Px4Peer` on a free UDP port (``peer_kw``:
    its options, e.g. ``params=``, ``loss=``, ``uid=``) and a :class:`~px4_bridge.link.MavLink`
    connected to it (``decode`` as MavLink takes it); yields ``(peer, link)`` once and closes
    both after, so a pytest fixture is ``yield from peer_and_link(...)``."""
    from .link import MavLink
    from .peer import Px4Peer
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=125.0, **peer_kw).start()
    link = None
    try:
        link = MavLink(f"udpin:127.0.0.1:{port}", decode=decode).connect(5.0)
        yield peer, link
    finally:
        if link is not None:
            link.close()
        peer.stop()
