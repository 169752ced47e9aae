"""Give a vehicle back its parameters after a bridge was killed: ``python -m px4_bridge.restore FILE``.

The bridge writes the original value of every parameter it is about to change into a small
JSON file *before* it sends the first PARAM_SET (``params.OriginalsStore``; ``evaluate.py``
puts it in its run dir as ``px4_params_original.json``; the log names it), with the identity
of the vehicle it read them from (system, component, autopilot type, board uid where the
link gave it: ``vehicle_identity.py``). It removes the file once everything is confirmed
back, so a file that is still there after a run means a bridge that died (``kill -9``, a
power cut) or a parameter the vehicle did not take back.

This tool checks the file before it touches anything: it names only parameters the bridge
owns (``params.OWNED``), with finite values inside PX4's ranges; it connects to the
autopilot the file was written for (its URL, or ``--url``) and checks that it is that
vehicle. Then it writes every original back, paced like the bridge (``param_pacing.py``),
reads each one back until the vehicle holds it (``ParamClient.restore``), logs each value,
and removes the file when all are back. ``--force`` applies a file whose identity does not
match (or that records none) or whose values are outside PX4's ranges, with a warning;
names the bridge does not own are never written. ``--time-scale``: the vehicle's speed (a
lockstep SITL at PX4_SIM_SPEED_FACTOR), so that the quiet gaps are in its seconds.

Exit codes: 0 everything restored (read back); 1 the vehicle did not answer, or some
parameter is not back (each logged; the file keeps those); 2 a bad file, parameters the
bridge does not own, bad values, or a different autopilot (one line naming the file and
both identities; nothing written).
"""
from __future__ import annotations

import argparse
import logging
import sys

from .clock import Clock
from .link import DEFAULT_URL, LinkError, MavLink
from .params import OriginalsRefused, OriginalsStore, ParamClient, read_originals, value_problem

log = logging.getLogger("px4_bridge.restore")


def restore_file(path: str, url: str = None, connect_timeout: float = 15.0, param_timeout: float = 0.5,
                 retries: int = 8, force: bool = False, time_scale: float = 1.0) -> int:
    """Restore the parameters in ``path``; returns the exit code of the module docstring."""
    try:
        data = read_originals(path)
    except ValueError as e:
        log.error("%s", e)
        return 2
    if not data["params"]:
        log.info("%s: nothing to restore", path)
        return 0
    bad = [p for p in (value_problem(k, v) for k, v in sorted(data["params"].items())) if p]
    if bad and not force:  # (with --force the store warns)
        log.error("%s: %s; nothing changed (--force applies it anyway)", path, "; ".join(bad))
        return 2
    url = url or data.get("url") or DEFAULT_URL
    # decode everything: AUTOPILOT_VERSION (the board's uid) too; the clock at the vehicle's speed
    # (a lockstep SITL at PX4_SIM_SPEED_FACTOR), so the writes' quiet gaps are in its seconds
    link = MavLink(url, decode="all", clock=Clock(time_scale))
    try:
        link.connect(connect_timeout)
    except LinkError as e:
        log.error("%s: %s", path, e)
        return 1
    try:
        # the store reads the file again and checks it against this vehicle (ParamClient)
        pc = ParamClient(link, timeout=param_timeout, retries=retries, originals=OriginalsStore(path, force=force))
        log.info("restoring %d parameter(s) from %s on %s (%s)", len(pc.original), path,
                 pc.identity.describe() if pc.identity else f"system {link.target_system}", url)
        failed = pc.restore()
        pc.settle()  # what writes next (a bridge, a ground station) cannot meet the save this started
        return 1 if failed else 0
    except OriginalsRefused as e:
        log.error("%s", e)
        return 2
    finally:
        link.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m px4_bridge.restore", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", help="the originals file the bridge wrote (e.g. <eval run dir>/px4_params_original.json)")
    ap.add_argument("--url", default=None, help="pymavlink URL of the autopilot (default: the one in the file)")
    ap.add_argument("--timeout", type=float, default=15.0, help="s to wait for the autopilot's HEARTBEAT")
    ap.add_argument("--param-timeout", type=float, default=0.5, help="s per PARAM_SET / PARAM_REQUEST_READ try")
    ap.add_argument("--retries", type=int, default=8, help="writes per parameter at most (each read back)")
    ap.add_argument("--force", action="store_true",
                    help="apply a file written for another vehicle (or recording none), or with values outside "
                         "PX4's ranges (warns); parameters the bridge does not own are never written")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="vehicle s per wall s (PX4_SIM_SPEED_FACTOR of a lockstep SITL; 1 = real time)")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    for name, v, ok, want in (("--timeout", a.timeout, a.timeout > 0, "> 0 s"),
                              ("--param-timeout", a.param_timeout, a.param_timeout > 0, "> 0 s"),
                              ("--retries", a.retries, a.retries >= 0, "an integer >= 0"),
                              ("--time-scale", a.time_scale, 0 < a.time_scale < 1e3, "in (0, 1000)")):
        if not ok:
            log.error("%s must be %s, got %s", name, want, v)
            return 2
    return restore_file(a.file, a.url, a.timeout, a.param_timeout, a.retries, a.force, a.time_scale)


if __name__ == "__main__":
    sys.exit(main())
