"""Issue 14, findings 7-11 (the PX4 bridge) against the in-repo peer over real UDP on 127.0.0.1:
the originals file is on disk before the first PARAM_SET and parameters are given back on
every way out (a frozen peer, a killed bridge + ``python -m px4_bridge.restore``); the link
locks onto one autopilot; values PX4 holds are not re-sent; a parameter failure or a link
loss ends in a report, not a traceback; late ticks are ``aborted:late_ticks``, not a crash.

The last three tests (frozen peer, link loss mid-grid, late ticks) fly the model
(``OnlineController``, ``leadin``); the others do not touch it."""
from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import px4
from px4_bridge.backend import PX4Backend
from px4_bridge.link import MavLink
from px4_bridge.offboard import (CannotKeepUp, Diverged, Interrupted, LeftOffboard, OffboardConfig, OffboardSession,
                                 TelemetryLost, status_of)
from px4_bridge.params import OriginalsStore, ParamClient, mc_gains, mode_params, read_originals
from px4_bridge.peer import Px4Peer
from px4_bridge.testing import calibrated_time_scale, free_udp_port, peer_and_link, peer_process, stop_process

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = {"COM_DISARM_LAND": 0.3, "MPC_LAND_SPEED": 1.5}
RATES_VALUES, _ = mc_gains(np.asarray(DEFAULT_GAINS[6:9]), np.asarray(DEFAULT_GAINS[9:12]), SIH_QUADX, "rates")
CHANGED = [k for k, v in RATES_VALUES.items() if abs(v - px4.PARAMS[k].default) > 1e-9]
# a rates-mode flight also changes the parameters the mode depends on (params.mode_params)
FLIGHT_CHANGED = CHANGED + [k for k, v in mode_params("rates").items() if abs(v - px4.PARAMS[k].default) > 1e-9]


def _artefact(dt=0.01):
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=dt, gains=torch.tensor(DEFAULT_GAINS))


def _link(port, timeout=5.0):
    return MavLink(f"udpin:127.0.0.1:{port}").connect(timeout)


@pytest.fixture
def pair():
    yield from peer_and_link(params=FAST)


def _defaults(params: dict, names) -> bool:
    return all(abs(params[k] - px4.PARAMS[k].default) < 1e-6 for k in names)


# -- parameters: originals on disk first, nothing re-sent, exact restore ----------------------------
def test_originals_are_on_disk_before_the_first_param_set_and_the_file_goes_when_restored(pair, tmp_path, caplog):
    peer, link = pair
    path = tmp_path / "px4_params_original.json"
    seen = []
    send = link.send

    def spy(name, *args):
        if name == "param_set":  # what is on disk at the instant each PARAM_SET goes out
            seen.append((args[2].decode(), read_originals(str(path))["params"] if path.exists() else None))
        return send(name, *args)

    link.send = spy
    pc = ParamClient(link, rate_hz=100.0, originals=str(path))
    pc.set_many(RATES_VALUES)
    assert seen and all(on_disk is not None and name in on_disk for name, on_disk in seen)
    data = read_originals(str(path))
    assert data["system"] == 1 and data["component"] == 1 and data["url"] == link.url
    assert sorted(data["params"]) == sorted(CHANGED)
    assert all(data["params"][k] == pytest.approx(px4.PARAMS[k].default) for k in CHANGED)
    with caplog.at_level(logging.INFO, logger="px4_bridge.params"):
        assert pc.restore() == []
    assert _defaults(peer.params, CHANGED) and not path.exists()
    assert "parameters restored" in caplog.text and "MC_ROLLRATE_I=0.2" in caplog.text


def test_values_px4_already_holds_are_not_sent(pair):
    """Finding 9: MC_*RATE_K (1), MC_*RATE_FF and MC_YAWRATE_D (0) are already at their targets."""
    peer, link = pair
    pc = ParamClient(link, rate_hz=100.0)
    pc.set_many(RATES_VALUES)
    held = [k for k in RATES_VALUES if k not in CHANGED]
    assert {"MC_ROLLRATE_K", "MC_PITCHRATE_K", "MC_YAWRATE_K", "MC_YAWRATE_D"} <= set(held)
    assert not any(k in peer.param_sets for k in held) and pc.skipped == len(held)
    assert all(peer.param_sets[k] == 1 for k in CHANGED) and sorted(pc.original) == sorted(CHANGED)
    pc.set_many(RATES_VALUES)  # again: everything is held now, nothing goes out
    assert all(peer.param_sets[k] == 1 for k in CHANGED)
    pc.restore()


def test_gains_get_through_30_percent_loss_on_the_param_channel():
    """Finding 9 with the loss that made it fail: 30 % of every message type lost, each way
    (drawn per message type, so the same PARAM packets are lost on every run)."""
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=125.0, loss=0.3, seed=2).start()
    link = None
    try:
        link = _link(port, timeout=10.0)
        pc = ParamClient(link, rate_hz=100.0, timeout=0.1, retries=10)
        got = pc.set_many(RATES_VALUES)
        assert got == pytest.approx(RATES_VALUES, rel=1e-6)
        assert all(peer.params[k] == pytest.approx(v, rel=1e-6) for k, v in RATES_VALUES.items())
        assert "MC_YAWRATE_K" not in peer.param_sets and pc.resent > 0
        assert pc.restore() == [] and _defaults(peer.params, CHANGED)
    finally:
        if link is not None:
            link.close()
        peer.stop()


def test_a_parameter_px4_will_not_take_aborts_the_flight_into_a_report(pair, tmp_path):
    """Before arming: status aborted:params, no exception, what was set is given back."""
    peer, link = pair
    peer.drop("in", "PARAM_SET", count=10_000, param_id="MC_PITCHRATE_P")  # never reaches PX4
    backend = PX4Backend(url=link.url, param_rate_hz=100.0, param_timeout=0.1, param_retries=2, truth_rate_hz=0.0,
                         originals_file=str(tmp_path / "orig.json"))
    backend.link = link
    from metatune_torch.tasks import make_tasks
    from metatune_torch.disturbances import WindProfile
    tasks = make_tasks(["circle_2d"] * 2, [2.0, 2.0], [WindProfile()] * 2, 20, dt=0.01)
    log = backend.fly(_artefact(), tasks)
    assert log.status == ["aborted:params", "aborted:not_flown"] and not bool(log.crashed.any())
    assert "MC_PITCHRATE_P" in log.info["aborted"] and log.halt is None
    assert not peer.armed and "armed" not in [h for _, h in peer.history]
    assert _defaults(peer.params, CHANGED) and not (tmp_path / "orig.json").exists()
    backend.link = None


def test_status_of_each_way_a_flight_ends():
    assert status_of(Diverged("x")) == "crash"
    assert status_of(CannotKeepUp("x")) == "aborted:late_ticks"
    assert status_of(TelemetryLost("x")) == "aborted:link"
    assert status_of(LeftOffboard("x")) == "aborted:left_offboard"
    assert status_of(Interrupted("x")) == status_of(KeyboardInterrupt()) == "aborted:operator"


def test_a_store_keeps_the_first_originals_across_sessions(tmp_path):
    """The next flight never records an earlier flight's changes as its originals."""
    path = str(tmp_path / "o.json")
    a = OriginalsStore(path)
    a.remember("MC_ROLLRATE_I", 0.2)
    b = OriginalsStore(path)  # a later session (or a flight after a lost link) on the same file
    b.remember("MC_ROLLRATE_I", 0.0)
    assert b.snapshot() == {"MC_ROLLRATE_I": 0.2} and read_originals(path)["params"] == {"MC_ROLLRATE_I": 0.2}
    b.forget("MC_ROLLRATE_I")
    assert not os.path.exists(path)


# -- one autopilot -------------------------------------------------------------------------------------
def test_two_autopilots_with_sysid_1_only_the_first_is_flown():
    port = free_udp_port()
    first = Px4Peer(port, 0, boot_delay=0.1, rate_hz=125.0, params=FAST).start()
    link = MavLink(f"udpin:127.0.0.1:{port}")
    second = None
    try:
        link.connect(5.0)
        second = Px4Peer(port, 0, boot_delay=0.0, rate_hz=125.0, params=FAST).start()  # same sysid 1, compid 1
        link.wait_for(lambda: link.foreign, 3.0, "the second autopilot's traffic")
        cfg = OffboardConfig(prestream_s=0.2)
        session = OffboardSession(link, cfg, SIH_QUADX, ParamClient(link, rate_hz=100.0))
        session.params.set("MC_ROLLRATE_P", 0.3)
        session.enter()
        assert first.armed and first.mode_name == "OFFBOARD"
        assert not second.armed and second.mode_name == "AUTO.LOITER" and second.history == []
        assert second.type_masks == {} and second.param_sets == {} and second.params["MC_ROLLRATE_P"] == 0.15
        assert all(addr is not None and addr[1] == second.port for addr, _, _ in link.foreign)
        assert session.land("test")
        assert not first.armed and first.params["MC_ROLLRATE_P"] == pytest.approx(0.15)
    finally:
        link.close()
        first.stop()
        if second is not None:
            second.stop()


# -- kill -9 of the bridge, then python -m px4_bridge.restore ------------------------------------------
BRIDGE = """
import sys, time, numpy as np
from px4_bridge.link import MavLink
from px4_bridge.params import ParamClient, mc_gains
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
link = MavLink(sys.argv[1]).connect(10.0)
values, _ = mc_gains(np.asarray(DEFAULT_GAINS[6:9]), np.asarray(DEFAULT_GAINS[9:12]), SIH_QUADX, "rates")
ParamClient(link, rate_hz=100.0, originals=sys.argv[2]).set_many(values)
print("changed", flush=True)
time.sleep(120)   # flying, as far as anyone can tell: killed here
"""


def test_kill_9_of_the_bridge_then_restore_gives_the_parameters_back(tmp_path):
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=125.0).start()
    path = tmp_path / "px4_params_original.json"
    url = f"udpin:127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-c", BRIDGE, url, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):  # up to ~60 s for the bridge to start and change its parameters
            if all(peer.param_sets.get(k) for k in CHANGED) or proc.poll() is not None:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.stderr.read()
        assert not _defaults(peer.params, CHANGED) and path.exists()
        proc.send_signal(signal.SIGKILL)  # kill -9: no finally, no atexit
        proc.wait(10)
        assert sorted(read_originals(str(path))["params"]) == sorted(CHANGED)
        assert peer.params["MC_ROLLRATE_I"] == 0.0  # left changed by the dead bridge
        r = subprocess.run([sys.executable, "-m", "px4_bridge.restore", str(path)], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        assert _defaults(peer.params, CHANGED) and not path.exists()
        assert "parameters restored" in r.stderr and "MC_ROLLRATE_I=0.2" in r.stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        peer.stop()


def test_restore_cli_refuses_a_bad_file_and_another_autopilot(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = subprocess.run([sys.executable, "-m", "px4_bridge.restore", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "not a readable originals file" in r.stderr and "Traceback" not in r.stderr
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.1, rate_hz=125.0).start()
    try:
        other = tmp_path / "other.json"
        other.write_text(json.dumps({"format": "px4-bridge-originals/1", "url": f"udpin:127.0.0.1:{port}",
                                     "system": 7, "component": 1, "params": {"MC_ROLLRATE_I": 0.5}}))
        r = subprocess.run([sys.executable, "-m", "px4_bridge.restore", str(other)], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and "system 7" in r.stderr and other.exists()
        assert peer.params["MC_ROLLRATE_I"] == pytest.approx(0.2)  # nothing written to the wrong vehicle
    finally:
        peer.stop()


# -- flights ---------------------------------------------------------------------------------------------
def _tasks(n_tasks, steps=150):
    from metatune_torch.disturbances import WindProfile
    from metatune_torch.tasks import make_tasks
    return make_tasks(["circle_2d"] * n_tasks, [1.0] * n_tasks, [WindProfile()] * n_tasks, steps, dt=0.01,
                      altitude=1.0, size=1.0)


def test_a_frozen_peer_gets_its_parameters_back_and_it_is_logged(tmp_path, monkeypatch, caplog):
    """Finding 7: the peer is SIGSTOPped mid-task for longer than heartbeat_timeout. The bridge
    aborts (aborted:link), waits for the vehicle to answer again, restores every parameter
    (logged) and lands it; the originals file is gone. The peer runs in its own process, so
    that it can be frozen like a hung PX4.

    The freeze must be what ends the flight. A loaded machine slows the peer's clock (its
    1 Hz HEARTBEAT then comes less often in wall time: 2 s apart under load, past the 1.5 s
    timeout here), so both sides run at the time scale measured now
    (``testing.calibrated_time_scale``), the freeze and every timeout in vehicle seconds; a
    try whose link was lost before the freeze is the machine's doing and is flown again at
    half the scale (at most 3 tries)."""
    from px4_bridge.offboard import OffboardLoop

    tick, frozen, proc = OffboardLoop._tick, [], [None]
    freeze_s = 2.5  # vehicle s, > heartbeat_timeout

    def tick_then_freeze(self, ctl, chunk, k, *a, **kw):
        out = tick(self, ctl, chunk, k, *a, **kw)
        if not frozen and chunk.name == "task 0" and k == 20:
            os.kill(proc[0].pid, signal.SIGSTOP)
            frozen.append(threading.Timer(self.link.clock.wall(freeze_s), os.kill, (proc[0].pid, signal.SIGCONT)))
            frozen[0].start()
        return out

    monkeypatch.setattr(OffboardLoop, "_tick", tick_then_freeze)
    scale, tries = calibrated_time_scale(), []
    for attempt in range(3):
        port, proc[0] = peer_process("--rate", "125", "--boot-delay", "0.3", "--duration", "120", "--time-scale",
                                     str(scale), *[a for k, v in FAST.items() for a in ("--param", f"{k}={v}")],
                                     stderr=subprocess.DEVNULL)
        orig = tmp_path / f"px4_params_original_{attempt}.json"
        # connect_timeout: the peer process imports torch first (a minute and more on a loaded machine)
        backend = PX4Backend(url=f"udpin:127.0.0.1:{port}", time_scale=scale, connect_timeout=300.0 * scale,
                             settle_s=0.2, prestream_s=0.3, heartbeat_timeout=1.5, link_wait_s=20.0,
                             command_timeout=0.2, command_retries=2, max_late_fraction=2.0, param_rate_hz=100.0,
                             v_max=3.0, a_max=6.0, originals_file=str(orig))
        caplog.clear()
        try:
            with caplog.at_level(logging.INFO):
                log = backend.fly(_artefact(), _tasks(1))
            tries.append((scale, log.status, bool(frozen)))
            if frozen:
                assert log.status == ["aborted:link"] and log.halt is None, tries
                link = backend.link
                values = {k: ParamClient(link).get(k) for k in FLIGHT_CHANGED}
                assert all(values[k] == pytest.approx(px4.PARAMS[k].default) for k in FLIGHT_CHANGED), values
                assert "parameters restored" in caplog.text and "MC_ROLLRATE_I=0.2" in caplog.text
                assert not orig.exists() and log.info["params_left_changed"] == {}
                return
        finally:
            if frozen:
                frozen[0].join()
            backend.close()
            try:
                os.kill(proc[0].pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            stop_process(proc[0])
        scale /= 2.0
    pytest.fail(f"the link was lost before the freeze at every time scale: {tries}")


def test_link_loss_mid_grid_writes_the_report_of_what_was_flown(tmp_path, monkeypatch):
    """Finding 10: the peer dies during the second task of the baseline's flight. The bridge
    stops waiting once nothing answers (link_wait_s, never land_timeout), the grid halts, and
    the report says which flight ended how."""
    from metatune_torch.evaluation.grid import GridSpec, run_grid
    from metatune_torch.evaluation.report import write_report
    from px4_bridge.offboard import OffboardLoop

    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=125.0, params=FAST).start()
    backend = PX4Backend(url=f"udpin:127.0.0.1:{port}", settle_s=0.2, prestream_s=0.2, heartbeat_timeout=2.0,
                         link_wait_s=1.5, land_timeout=120.0, command_timeout=0.2, command_retries=1,
                         max_late_fraction=2.0, param_rate_hz=100.0, v_max=3.0, a_max=6.0)
    backend.set_run_dir(str(tmp_path))
    tick = OffboardLoop._tick

    def tick_then_kill(self, ctl, chunk, k, *a, **kw):
        out = tick(self, ctl, chunk, k, *a, **kw)
        if chunk.name == "task 1" and k == 20 and peer.ep is not None:
            peer.stop()  # the autopilot is gone: nothing answers any more
        return out

    monkeypatch.setattr(OffboardLoop, "_tick", tick_then_kill)
    spec = GridSpec(speeds=(1.0, 1.5), wind_levels=(0,), kinds=("circle_2d",), seeds=(0,), duration=0.5,
                    cells_per_batch=2)
    arts = {"baseline": _artefact(), "policy": _artefact()}
    t0 = time.monotonic()
    try:
        res = run_grid(backend, arts, spec, progress=False)
    finally:
        backend.close()
    took = time.monotonic() - t0
    assert took < 60.0, took  # land_timeout is 120 s: it was not waited out on the dead link
    assert res.halted and "lost" in res.halted
    write_report(res, str(tmp_path), plots=False)
    with open(tmp_path / "flights.csv") as f:
        rows = [(r["speed_mps"], r["method"], r["status"]) for r in csv.DictReader(f)]
    assert rows == [("1.0", "baseline", "ok"), ("1.5", "baseline", "aborted:link"),
                    ("1.0", "policy", "aborted:not_flown"), ("1.5", "policy", "aborted:not_flown")]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["halted"] == res.halted and summary["flights"][0]["rmse"] is not None
    left = read_originals(str(tmp_path / "px4_params_original.json"))["params"]  # kept for px4_bridge.restore
    assert sorted(left) == sorted(FLIGHT_CHANGED) and "MC_YAW_TQ_CUTOFF" in left
    peer.stop()


@pytest.fixture
def grounded_pair():
    """A peer whose auto-disarms are off (the vehicle may sit armed on the ground) and a link."""
    yield from peer_and_link(params={"COM_DISARM_LAND": -1.0, "COM_DISARM_PRFLT": -1.0})


def test_late_ticks_are_an_abort_not_a_crash(grounded_pair, monkeypatch):
    """Finding 11: a companion that cannot keep up (here: every tick takes 1.5 control periods).
    The vehicle stays on the ground (reference 5 cm below it) and PX4's auto-disarms are off,
    so nothing but the late ticks ends the run."""
    from px4_bridge import leadin
    from px4_bridge.convert import yaw_from_R
    from px4_bridge.offboard import OffboardLoop
    from metatune_torch.online import OnlineController

    peer, link = grounded_pair
    cfg = OffboardConfig(prestream_s=0.2, telemetry_timeout=1.0)  # a starved peer thread is not the point here
    params = ParamClient(link, rate_hz=100.0)
    session = OffboardSession(link, cfg, SIH_QUADX, params)
    loop = OffboardLoop(link, _artefact(), cfg, params)
    loop.apply_gains(torch.tensor(DEFAULT_GAINS))
    est = link.wait_estimate()
    chunk = leadin.hover(est.p + [0.0, 0.0, 0.05], yaw_from_R(est.R), 3.0, loop.dt)
    tick = OffboardLoop._tick

    def slow(self, *a, **kw):  # each tick takes 1.5 control periods: the schedule slips by half a period a tick
        out = tick(self, *a, **kw)
        link.clock.sleep(1.5 * self.dt)
        return out

    monkeypatch.setattr(OffboardLoop, "_tick", slow)
    session.enter()
    with pytest.raises(CannotKeepUp, match="cannot keep up") as e:
        loop.run(OnlineController(_artefact(), 1), chunk)
    assert status_of(e.value) == "aborted:late_ticks" and e.value.action == cfg.on_divergence
    session.leave(e.value.action, str(e.value))
    link.disarm(force=True)
