"""``python -m px4_bridge.peer``: run the PX4-like peer (``vehicle.Px4Peer``) until Ctrl-C or ``--duration``.

``--onboard <artefact.pt>``: as a PX4 built with the ``metatune_onboard`` module for that
artefact's loop (``onboard.OnboardModule``; fly the peer at a multiple of the module's rate,
e.g. ``--rate 200`` for a 5 ms artefact, for the module's commands to be held exactly a tick).
"""
from __future__ import annotations

import argparse
import logging

from .vehicle import Px4Peer

log = logging.getLogger("px4_bridge.peer.vehicle")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m px4_bridge.peer", description="PX4-like MAVLink peer on 127.0.0.1")
    ap.add_argument("--remote-port", type=int, default=14540, help="companion's port (PX4 sends there)")
    ap.add_argument("--local-port", type=int, default=14580, help="port the peer listens on")
    ap.add_argument("--time-scale", type=float, default=1.0, help="vehicle seconds per wall second")
    ap.add_argument("--rate", type=float, default=250.0, help="physics/control rate, Hz (vehicle time)")
    ap.add_argument("--loss", type=float, default=0.0, help="packet loss probability, each direction")
    ap.add_argument("--delay", type=float, default=0.0, help="one-way delay, s")
    ap.add_argument("--jitter", type=float, default=0.0, help="extra uniform delay in [0, jitter] s (reorders)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--boot-delay", type=float, default=1.5, help="s before the first HEARTBEAT (PX4 ≈ 1.5 s)")
    ap.add_argument("--est-bias", type=float, nargs=3, default=(0.0, 0.0, 0.0), help="estimate position bias, m NED")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many vehicle seconds")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="initial parameter value")
    ap.add_argument("--clock-stop", action="append", nargs=2, type=float, default=[], metavar=("T", "D"),
                    help="at vehicle time T s stand still for D s (wall s at time scale 1), clock and telemetry included "
                         "(a lockstep SITL starved of CPU; repeatable)")
    ap.add_argument("--drop", action="append", default=[], metavar="DIR,TYPE[,skip=N][,count=N][,FIELD=VALUE]",
                    help="drop chosen messages exactly, e.g. out,PARAM_VALUE,skip=1,param_id=MC_ROLLRATE_P "
                         "(DIR in: from the companion, out: to it; repeatable)")
    ap.add_argument("--uid", type=lambda v: int(v, 0), default=None, help="board uid in AUTOPILOT_VERSION (0x...)")
    ap.add_argument("--autosave-s", type=float, default=None, help="s one parameter autosave lasts")
    ap.add_argument("--onboard", metavar="ARTEFACT.pt", default=None,
                    help="run the metatune_onboard module for this artefact's loop (issue 23)")
    ap.add_argument("--onboard-land", action="store_true",
                    help="the module's -l option: AUTO.LAND (not AUTO.LOITER) on a stale stream")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    import torch
    torch.set_num_threads(1)  # B = 1: more threads only add overhead, and the bridge shares the CPU
    try:
        params = {k: float(v) for k, v in (s.split("=", 1) for s in a.param)}
    except ValueError:
        ap.error("--param takes NAME=VALUE")
    extra = {k: v for k, v in (("uid", a.uid), ("autosave_s", a.autosave_s)) if v is not None}
    if a.onboard_land and a.onboard is None:
        ap.error("--onboard-land needs --onboard")
    if a.onboard is not None:
        from metatune_torch.artefact import load_artefact
        try:
            extra.update(onboard=load_artefact(a.onboard), onboard_land=a.onboard_land)
        except (OSError, ValueError) as e:
            ap.error(f"--onboard {a.onboard}: {e}")
    try:
        peer = Px4Peer(a.remote_port, a.local_port, time_scale=a.time_scale, rate_hz=a.rate, loss=a.loss,
                       delay=a.delay, jitter=a.jitter, seed=a.seed, boot_delay=a.boot_delay, est_bias=tuple(a.est_bias),
                       params=params, duration=a.duration, clock_stops=[tuple(x) for x in a.clock_stop],
                       drops=a.drop, **extra)
    except ValueError as e:
        ap.error(str(e))
    try:
        peer.run()
    except KeyboardInterrupt:
        log.info("peer: interrupted")


if __name__ == "__main__":
    main()
