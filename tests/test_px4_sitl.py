"""Opt-in: the companion loop flies a real PX4 v1.16.0 SITL (SIH quad-X) and gives PX4 its
parameters back.

Skipped unless ``PX4_SITL_DIR`` points at a built PX4 checkout (``python -m px4_bridge.sitl
checkout`` / ``build``, see ``px4_bridge/README.md`` "Real PX4 SITL"), and always in CI::

    PX4_SITL_DIR=<PX4 checkout> python -m pytest -m px4_sitl -q tests/test_px4_sitl.py

A fresh SITL is started (``sitl.SitlProcess``), the default gains fly one 2D circle
(2 m/s, 5 s: arm, OFFBOARD, take-off, lead-in, circle, brake, land), and the test checks the
status, the tracking, that the originals file is gone and that every MC_* parameter the
flight changed reads back as it read before. ``PX4_SITL_SPEED_FACTOR`` (default 1) runs SIH
in lockstep slow motion with the bridge's ``time_scale`` matched; a flight the bridge reports
as not kept up (``aborted:late_ticks``) is flown once more on a fresh SITL at half that speed,
and that retry is reported: a ``SlowerRetry`` warning in pytest's summary ("1 passed, 1 warning").
``PX4_SITL_INSTANCE`` (default 0) runs PX4 instance i (``px4 -i i``, offboard link on UDP
14540 + i), so the test does not share a port with another SITL or bridge on the machine.
"""
from __future__ import annotations

import logging
import math
import os
import warnings

import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.evaluation.grid import cell_tasks
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import params as P
from px4_bridge.sitl import SitlProcess

PX4_DIR = os.environ.get("PX4_SITL_DIR")
INSTANCE = int(os.environ.get("PX4_SITL_INSTANCE", "0"))  # px4 -i: UDP 14540 + i, beside another SITL

pytestmark = [
    pytest.mark.px4_sitl,
    pytest.mark.skipif(bool(os.environ.get("CI")), reason="real PX4 SITL flights never run in CI"),
    pytest.mark.skipif(not PX4_DIR or not SitlProcess(PX4_DIR).built,
                       reason="opt-in: set PX4_SITL_DIR to a built PX4 v1.16 checkout (python -m px4_bridge.sitl "
                              "checkout/build --px4 <dir>) and run with -m px4_sitl"),
]

class SlowerRetry(UserWarning):
    """The 1x flight did not keep up; the test passed on its slower retry."""


MC = P.ATT_P + P.RATE_P + P.RATE_I + P.RATE_D + P.RATE_FF + P.RATE_K
DT = 0.005


def _fly(speed_factor: float, tmp_path):
    from px4_bridge.backend import PX4Backend
    from px4_bridge.link import MavLink

    art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS, dtype=torch.float64))
    tasks = cell_tasks([(2.0, 0, "circle_2d")], [0], int(round(5.0 / DT)), DT)
    originals = tmp_path / f"originals-{speed_factor:g}.json"
    sitl = SitlProcess(PX4_DIR, speed_factor=None if speed_factor == 1 else speed_factor, instance=INSTANCE)
    sitl.start(timeout=90.0)
    be = PX4Backend(sitl.url, time_scale=speed_factor, vehicle=SIH_QUADX, originals_file=str(originals))
    try:
        link = MavLink(be.url, clock=be.clock).connect(15.0)
        be.link = link  # one link for the reads before, the flight and the reads after
        before = {n: P.ParamClient(link).get(n) for n in MC}
        fl = be.fly(art, tasks)
        be.restore_params()
        after = {n: P.ParamClient(link).get(n) for n in MC}
        return fl, before, after, originals, sitl.log_text()
    finally:
        be.close()
        sitl.stop()


def test_default_gains_fly_a_circle_on_px4_sitl(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    sf = float(os.environ.get("PX4_SITL_SPEED_FACTOR", "1"))
    fl, before, after, originals, px4_log = _fly(sf, tmp_path)
    if fl.statuses()[0] == "aborted:late_ticks":
        warnings.warn(SlowerRetry(f"the companion loop could not keep up with PX4 SITL at speed factor {sf:g} "
                                  f"({fl.info.get('overruns')} of {fl.info.get('ticks')} ticks late): passed only "
                                  f"when flown again at {sf / 2:g}"))
        fl, before, after, originals, px4_log = _fly(sf / 2, tmp_path)
    info = fl.info
    assert fl.statuses() == ["ok"], (fl.statuses(), info.get("aborted"))
    assert fl.halt is None
    assert info["truth_source"] == "hil_state_quaternion"
    assert info["mc_params"], "the flight set no MC_* gains"
    rmse_est, rmse_truth = info["rmse_est"][0], info["rmse_truth"][0]
    # a sanity bound only (it flew the circle, not somewhere else): on the 2-core machine this
    # was written on, the default gains gave 0.9-2.7 m against the estimate on this task
    # (benchmarks/px4_vs_stock.py compares them with PX4's own controller)
    assert math.isfinite(rmse_est) and rmse_est < 3.5, info
    assert math.isfinite(rmse_truth) and rmse_truth < 3.5, info
    # parameters given back: no originals file, every MC_* as it read before the flight
    assert not originals.exists(), originals.read_text()
    assert info["params_left_changed"] == {}
    for n in MC:
        assert math.isclose(after[n], before[n], rel_tol=1e-6, abs_tol=1e-6), (n, before[n], after[n])
    assert "Ready for takeoff" in px4_log


def test_the_onboard_module_flies_a_circle_inside_px4_sitl(tmp_path):
    """backend.mode=onboard on a build with the module (``sitl build --onboard <artefact>`` for a
    loop like the default gains' one; skipped otherwise): the default gains fly the same 2D circle
    inside PX4, at speed factor 1 whatever the load (the loop runs on PX4's clock; the companion
    only streams ahead), and PX4 lands and disarms."""
    from px4_bridge.backend import PX4Backend
    from px4_bridge.onboard_build import sources

    from metatune_torch.closed_loop import ClosedLoop, loop_settings

    sitl = SitlProcess(PX4_DIR, instance=INSTANCE)
    if not sitl.onboard_built:
        pytest.skip("this PX4 build has no metatune_onboard module (python -m px4_bridge.sitl build --onboard ...)")
    # the loop train.py's presets fly (limits, motor lag, ESO saturation): the module of a build for them
    art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS, dtype=torch.float64),
                   loop=loop_settings(ClosedLoop.default(SIH_QUADX, DT)))
    tasks = cell_tasks([(2.0, 0, "circle_2d")], [0], int(round(5.0 / DT)), DT)
    sitl.start(timeout=90.0)
    be = PX4Backend(sitl.url, vehicle=SIH_QUADX, originals_file=str(tmp_path / "originals.json"), mode="onboard",
                    state_source="mocap")
    try:
        fl = be.fly(art, tasks)
    finally:
        be.close()
        sitl.stop()
    info = fl.info
    if fl.statuses() == ["aborted:onboard_refused"]:
        pytest.skip(f"the module was built for another loop than the default gains' (digest "
                    f"{sources(art).digest}): {info.get('aborted')}")
    assert fl.statuses() == ["ok"], (fl.statuses(), info.get("aborted"))
    assert fl.halt is None and info["onboard_last_state"] in ("IDLE", "ENGAGED")
    assert info["onboard_fallbacks"] == 0
    assert math.isfinite(info["rmse_truth"][0]) and info["rmse_truth"][0] < 0.5, info["rmse_truth"]
    assert info["params_left_changed"] == {}
