"""Give a vehicle back its parameters after a bridge was killed: ``python -m px4_bridge.restore FILE``.

The bridge writes the original value of every parameter it is about to change into a small
JSON file *before* it sends the first PARAM_SET (``params.OriginalsStore``; ``evaluate.py``
puts it in its run dir as ``px4_params_original.json``; the log names it). It removes the
file once everything is restored, so a file that is still there after a run means a bridge
that died (``kill -9``, a power cut) with the vehicle's parameters changed. This tool
connects to the autopilot the file was written for (its URL, or ``--url``), checks that it
is the same system and component, writes every original back (confirmed by PARAM_VALUE,
retried), logs each value, and removes the file when all are back.

Exit codes: 0 everything restored; 1 the vehicle did not answer, or some parameter could not
be restored (the file keeps those); 2 a bad file or a different autopilot at the URL.
"""
from __future__ import annotations

import argparse
import logging
import sys

from .link import DEFAULT_URL, LinkError, MavLink
from .params import OriginalsStore, ParamClient, read_originals

log = logging.getLogger("px4_bridge.restore")


def restore_file(path: str, url: str = None, connect_timeout: float = 15.0, param_timeout: float = 0.5,
                 retries: int = 8) -> int:
    """Restore the parameters in ``path``; returns the exit code of the module docstring."""
    try:
        data = read_originals(path)
    except ValueError as e:
        log.error("%s", e)
        return 2
    if not data["params"]:
        log.info("%s: nothing to restore", path)
        return 0
    url = url or data.get("url") or DEFAULT_URL
    link = MavLink(url)
    try:
        link.connect(connect_timeout)
    except LinkError as e:
        log.error("%s: %s", path, e)
        return 1
    try:
        want = (data.get("system"), data.get("component"))
        got = (link.target_system, link.target_component)
        if None not in want and tuple(want) != got:
            log.error("%s was written for system %s component %s, but the autopilot on %s is system %s component %s; "
                      "nothing changed", path, want[0], want[1], url, got[0], got[1])
            return 2
        log.info("restoring %d parameter(s) from %s on system %d component %d (%s)", len(data["params"]), path,
                 got[0], got[1], url)
        pc = ParamClient(link, timeout=param_timeout, retries=retries, originals=OriginalsStore(path))
        failed = pc.restore()
        return 1 if failed else 0
    finally:
        link.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m px4_bridge.restore", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", help="the originals file the bridge wrote (e.g. <eval run dir>/px4_params_original.json)")
    ap.add_argument("--url", default=None, help="pymavlink URL of the autopilot (default: the one in the file)")
    ap.add_argument("--timeout", type=float, default=15.0, help="s to wait for the autopilot's HEARTBEAT")
    ap.add_argument("--param-timeout", type=float, default=0.5, help="s per PARAM_SET try")
    ap.add_argument("--retries", type=int, default=8, help="PARAM_SET retries per parameter")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    return restore_file(a.file, a.url, a.timeout, a.param_timeout, a.retries)


if __name__ == "__main__":
    sys.exit(main())
