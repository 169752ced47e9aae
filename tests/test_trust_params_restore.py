"""Issue 24 items 13-14 and issue 22 item 5: the bridge's parameters are given back for real, only
to the vehicle they came from, and never written while PX4 saves them.

13. A PARAM_SET whose confirming PARAM_VALUE is lost has still changed the vehicle: the restore
    reads every parameter back and writes until the vehicle holds the original; the originals
    file goes only then (Python API, ``PX4Backend.fly`` and ``evaluate.py`` in a subprocess).
14. An originals file is applied only to the vehicle it records (system, component, autopilot,
    type, board uid) and only for parameters the bridge owns, with valid values
    (``python -m px4_bridge.restore`` in a subprocess, and the bridge itself).
22.5 Writes go out in bursts of <= 200 ms with >= 2.5 s from a burst's first write to the next
    write, on the caller's clock: checked on a fake clock and link (deterministic), and against
    the peer's model of PX4's autosave over real UDP.

Network: 127.0.0.1 only (the in-repo peer)."""
from __future__ import annotations

import csv
import json
import logging
import os
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import px4
from px4_bridge.link import LinkTimeout, M, MavLink
from px4_bridge.param_pacing import WritePacer
from px4_bridge.params import (OWNED, OriginalsRefused, OriginalsStore, ParamClient, ParamError, mc_gains, mode_params,
                               read_originals)
from metatune_torch.evaluation.backend import BackendError
from px4_bridge.peer import Px4Peer
from px4_bridge.peer.vehicle import DEFAULT_UID
from px4_bridge.testing import calibrated_time_scale, free_udp_port, peer_and_link, peer_process, stop_process

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = {"COM_DISARM_LAND": 0.3, "MPC_LAND_SPEED": 1.5}
RATES_VALUES, _ = mc_gains(np.asarray(DEFAULT_GAINS[6:9]), np.asarray(DEFAULT_GAINS[9:12]), SIH_QUADX, "rates")
CHANGED = sorted(k for k, v in RATES_VALUES.items() if abs(v - px4.PARAMS[k].default) > 1e-9)
FLIGHT_CHANGED = sorted(CHANGED + [k for k, v in mode_params("rates").items()
                                   if abs(v - px4.PARAMS[k].default) > 1e-9])
PEER_ID = {"system": 1, "component": 1, "autopilot": M.MAV_AUTOPILOT_PX4, "vehicle_type": M.MAV_TYPE_QUADROTOR}


def _f32(v):
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _all_back(params: dict, names=OWNED) -> bool:
    return all(_f32(params[k]) == _f32(px4.PARAMS[k].default) for k in names)


# -- a fake vehicle on a fake clock: the pacing, deterministically ------------------------------------
class FakeClock:
    """Bridge seconds that pass only when something sleeps or waits."""

    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def sleep(self, dt):
        if dt > 0:
            self.t += dt


class ScaledClock:
    """A vehicle clock running at ``scale`` of ``base`` (a lockstep SITL at PX4_SIM_SPEED_FACTOR),
    or standing still from ``stop_at`` on (a frozen one)."""

    def __init__(self, base, scale, stop_at=None):
        self.base, self.scale, self.stop_at = base, scale, stop_at

    def now(self):
        t = self.base.now() * self.scale
        return t if self.stop_at is None else min(t, self.stop_at)


class FakeLink:
    """What ``ParamClient`` uses of ``MavLink``, in front of a vehicle that answers each
    PARAM_SET / PARAM_REQUEST_READ ``rtt`` s later (telemetry every 10 ms meanwhile), on a
    fake clock; ``lose`` lists PARAM_VALUEs to lose as (name, k): the k-th of that name."""

    def __init__(self, clock, vclock=None, rtt=0.004, lose=(), armed=False):
        self.clock, self.vclock, self.rtt = clock, vclock or clock, rtt
        self.vehicle = {k: float(s.default) for k, s in px4.PARAMS.items()}
        self.params, self.counts, self._last = {}, {}, {}
        self._cv = threading.Condition()
        self.target_system = self.target_component = 1
        self.url, self.decode, self.conn, self.armed = "fake:", "all", None, armed
        self.writes = []            # (vehicle time, name, value) of every PARAM_SET
        self.lose, self._k, self._due, self._answers = set(lose), {}, [], 0

    @property
    def _seq(self):  # every message counts: 100 Hz of telemetry and the answers
        return int(self.clock.now() * 100) + self._answers

    def send(self, name, *args):
        if name == "param_set":
            pid, value, ptype = args[2].decode(), args[3], args[4]
            if ptype == M.MAV_PARAM_TYPE_INT32:
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])
            self.vehicle[pid] = _f32(value)
            self.writes.append((self.vclock.now(), pid, self.vehicle[pid]))
        elif name == "param_request_read":
            pid = args[2].decode()
        else:
            return
        k = self._k[pid] = self._k.get(pid, 0) + 1
        if (pid, k) not in self.lose:
            self._due.append((self.clock.now() + self.rtt, pid, self.vehicle[pid]))

    def command_long(self, *a, **kw):
        raise LinkTimeout("the fake vehicle does not answer commands")

    def _deliver(self):
        for item in [d for d in self._due if d[0] <= self.clock.now()]:
            self._due.remove(item)
            self._answers += 1
            self.params[item[1]] = (item[2], item[0], self._seq)

    def wait_for(self, predicate, timeout, what):
        deadline = self.clock.now() + timeout
        while True:
            self._deliver()
            v = predicate()
            if v:
                return v
            if self.clock.now() >= deadline:
                raise LinkTimeout(f"timed out after {timeout:.3g} s waiting for {what}")
            self.clock.t = min([deadline] + [d[0] for d in self._due if d[0] > self.clock.now()])


def burst_violations(write_times, burst_s=0.2, quiet_s=2.5):
    """Writes that break the schedule, found from the write times alone: each burst's writes
    within ``burst_s`` of its first, the next write ``quiet_s`` or more after it."""
    bad, first, bursts = [], None, 0
    for t in sorted(write_times):
        if first is not None and t - first <= burst_s + 1e-12:
            continue
        if first is not None and t - first < quiet_s - 1e-12:
            bad.append((first, t))
            continue
        first, bursts = t, bursts + 1
    return bad, bursts


def save_window_hits(write_times, quiet_s=2.5):
    """Writes inside [first + 0.3 s, first + quiet_s) of some burst's first write."""
    firsts, first = [], None
    for t in sorted(write_times):
        if first is None or t - first >= quiet_s - 1e-12:
            first = t
            firsts.append(t)
    return [(f, t) for f in firsts for t in write_times if f + 0.3 <= t < f + quiet_s - 1e-12]


def test_writes_go_in_bursts_that_never_meet_the_autosave(tmp_path):
    clock = FakeClock()
    link = FakeLink(clock)
    pc = ParamClient(link, rate_hz=50.0, timeout=0.3, retries=3, originals=str(tmp_path / "o.json"))
    want = {**RATES_VALUES, **mode_params("rates"), "MC_ROLL_P": 7.0, "MC_PITCH_P": 7.0, "MC_YAW_P": 3.0}
    got = pc.set_many(want)
    assert all(_f32(got[k]) == _f32(v) and link.vehicle[k] == _f32(v) for k, v in want.items())
    times = [t for t, _, _ in link.writes]
    assert len(times) == len(CHANGED) + 4  # + MC_YAW_TQ_CUTOFF and the three attitude gains; nothing resent
    bad, bursts = burst_violations(times)
    assert bad == [] and save_window_hits(times) == [] and bursts >= 2  # 50 Hz: ~10 writes per 0.2 s burst
    assert pc.pacer.waits == bursts - 1 and max(len(b) for b in pc.pacer.history) <= 11
    assert pc.restore() == [] and all(link.vehicle[k] == _f32(px4.PARAMS[k].default) for k in want)
    times = [t for t, _, _ in link.writes]
    assert burst_violations(times)[0] == [] and save_window_hits(times) == []
    # settle() returns after the quiet gap of the last burst: whatever writes next cannot meet that save
    assert clock.now() < pc.pacer.first + 2.5
    pc.settle()
    assert clock.now() >= pc.pacer.first + 2.5
    assert not (tmp_path / "o.json").exists()


def test_a_burst_that_would_run_over_is_cut_and_resumed_after_the_gap(tmp_path):
    """The PARAM_VALUE confirming MC_ROLLRATE_P is lost: its 0.3 s timeout runs past the burst,
    so its resend (and everything after it) waits for the gap; the restore loses the
    confirmation of MC_PITCHRATE_D's write too and still confirms it by reading it back."""
    clock = FakeClock()
    # MC_ROLLRATE_P: 1st PARAM_VALUE answers the read, the 2nd confirms the write (lost);
    # MC_PITCHRATE_D: read, write, restore's read, restore's write (lost), restore's read-back
    link = FakeLink(clock, lose={("MC_ROLLRATE_P", 2), ("MC_PITCHRATE_D", 4)})
    pc = ParamClient(link, rate_hz=50.0, timeout=0.3, retries=3, originals=str(tmp_path / "o.json"))
    got = pc.set_many(RATES_VALUES)
    assert all(_f32(got[k]) == _f32(v) for k, v in RATES_VALUES.items())
    rr = [t for t, n, _ in link.writes if n == "MC_ROLLRATE_P"]
    assert len(rr) == 2 and rr[1] - rr[0] >= 2.5 and pc.resent == 1 and pc.pacer.waits >= 1
    assert pc.restore() == []
    assert all(link.vehicle[k] == _f32(px4.PARAMS[k].default) for k in RATES_VALUES)
    assert sum(n == "MC_PITCHRATE_D" for _, n, _ in link.writes) == 2  # the lost confirmation: not resent
    times = [t for t, _, _ in link.writes]
    assert burst_violations(times)[0] == [] and save_window_hits(times) == []
    assert not (tmp_path / "o.json").exists()


def test_the_gap_is_kept_on_the_vehicle_clock_of_a_half_speed_lockstep_sim(tmp_path):
    """The caller's clock (a lockstep SITL at 0.5x): the windows hold in vehicle seconds, so
    the bridge waits 5 s of its own for a 2.5 s gap; a vehicle clock that stops is not waited
    on forever."""
    clock = FakeClock()
    vclock = ScaledClock(clock, 0.5)
    link = FakeLink(clock, vclock)
    # 20 Hz on the bridge's clock: 25 ms of vehicle time per write, 9 writes per burst
    pc = ParamClient(link, rate_hz=20.0, timeout=0.3, retries=3, originals=str(tmp_path / "o.json"), clock=vclock)
    pc.set_many({**RATES_VALUES, **mode_params("rates")})
    vtimes = [t for t, _, _ in link.writes]
    bad, bursts = burst_violations(vtimes)
    assert bad == [] and save_window_hits(vtimes) == [] and bursts >= 2
    assert clock.now() >= 2 * 2.5  # bridge seconds
    pc.restore()
    assert _all_back(link.vehicle) and burst_violations([t for t, _, _ in link.writes])[0] == []

    clock = FakeClock()
    frozen = ScaledClock(clock, 1.0, stop_at=1.0)  # stops during the gap after the first burst
    link = FakeLink(clock, frozen)
    pc = ParamClient(link, rate_hz=50.0, timeout=0.3, retries=1, originals=str(tmp_path / "f.json"), clock=frozen,
                     pacer=WritePacer(frozen, sleep=clock.sleep, stall_s=3.0))
    with pytest.raises(ParamError, match="stood still"):
        pc.set_many({**RATES_VALUES, "MC_ROLL_P": 7.0, "MC_PITCH_P": 7.0, "MC_YAW_P": 3.0})
    assert clock.now() < 10.0 and burst_violations([t for t, _, _ in link.writes])[0] == []


def test_writes_made_armed_keep_the_gap_after_the_disarm(tmp_path):
    """A board that saves to flash defers the save of a change made while armed until after the
    disarm: the first write once disarmed waits the quiet gap."""
    clock = FakeClock()
    link = FakeLink(clock, armed=True)
    pc = ParamClient(link, rate_hz=50.0, timeout=0.3, originals=str(tmp_path / "o.json"))
    pc.set("MC_ROLLRATE_P", 0.2)
    clock.sleep(10.0)          # long after the burst: an armed vehicle's save may still be pending
    link.armed = False
    t_disarmed = clock.now()
    pc.set("MC_PITCHRATE_P", 0.2)
    assert link.writes[-1][0] >= t_disarmed + 2.5
    clock.sleep(10.0)
    t = clock.now()
    pc.set("MC_YAWRATE_P", 0.3)  # written disarmed after a quiet gap: at once
    assert link.writes[-1][0] < t + 0.1
    for bad in ({"burst_s": 0.3}, {"quiet_s": 2.0}):
        with pytest.raises(ValueError):
            WritePacer(clock, **bad)


def test_peer_autosave_model_catches_writes_that_are_not_paced():
    """The peer models PX4's autosave: PARAM_SETs streamed without pauses (as the bridge wrote
    before the pacing) meet the save that the first one scheduled 300 ms later."""
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.1, rate_hz=125.0).start()
    link = MavLink(f"udpin:127.0.0.1:{port}")
    try:
        link.connect(5.0)
        for k in range(300):  # every 10 ms for up to 3 s (two saves at least, each 50 ms long)
            link.send("param_set", 1, 1, b"MC_ROLL_P", 6.0 + 0.001 * k, M.MAV_PARAM_TYPE_REAL32)
            link.clock.sleep(0.01)
            if peer.save_conflicts:
                break
        assert peer.saves and peer.save_conflicts, (peer.saves, peer.param_sets)
    finally:
        link.close()
        peer.stop()


# -- 13: a lost confirmation, over UDP ------------------------------------------------------------------
@pytest.fixture
def pair():
    yield from peer_and_link(params=FAST)


def test_a_set_whose_confirmation_is_lost_is_restored_by_reading_it_back(pair, tmp_path, caplog):
    """The PARAM_VALUE that confirms MC_ROLLRATE_P's PARAM_SET is lost (retries 0): the vehicle
    has 0.2828 with no confirmation. The restore reads it back and writes the original; the
    PARAM_VALUE confirming the restore's write of MC_PITCHRATE_P is lost too, and the read-back
    confirms it. The file goes only once both are back; no write met the peer's autosave."""
    peer, link = pair
    path = tmp_path / "px4_params_original.json"
    peer.drop("out", "PARAM_VALUE", skip=1, param_id="MC_ROLLRATE_P")      # 1: the read's answer
    peer.drop("out", "PARAM_VALUE", skip=3, param_id="MC_PITCHRATE_P")     # read, set, restore's read: 4th lost
    pc = ParamClient(link, rate_hz=100.0, timeout=0.3, retries=0, originals=str(path))
    with pytest.raises(ParamError, match="MC_ROLLRATE_P"):
        pc.set_many(RATES_VALUES)
    assert peer.params["MC_ROLLRATE_P"] == pytest.approx(RATES_VALUES["MC_ROLLRATE_P"], rel=1e-6)  # changed, unconfirmed
    assert "MC_ROLLRATE_P" not in pc.current and "MC_ROLLRATE_P" in read_originals(str(path))["params"]
    pc.set_many({k: v for k, v in RATES_VALUES.items() if k != "MC_ROLLRATE_P"})
    with caplog.at_level(logging.INFO, logger="px4_bridge.params"):
        assert pc.restore() == []
    assert _all_back(peer.params) and not path.exists() and pc.not_restored == {}
    assert peer.param_sets["MC_ROLLRATE_P"] == 2 and peer.param_sets["MC_PITCHRATE_P"] == 2
    assert peer.ep.stats["dropped_rule"] == 2
    assert "MC_ROLLRATE_P=0.15 (was 0.282843)" in caplog.text and "read back" in caplog.text
    assert peer.saves and peer.save_conflicts == []


def test_a_parameter_that_will_not_go_back_is_logged_and_kept(pair, tmp_path, caplog):
    """Every PARAM_SET of the restore for MC_ROLLRATE_I is lost: it is not back, the error names
    it with the vehicle's value and the original, the file keeps exactly it, the rest is back."""
    peer, link = pair
    path = tmp_path / "o.json"
    peer.drop("in", "PARAM_SET", skip=1, count=10_000, param_id="MC_ROLLRATE_I")
    pc = ParamClient(link, rate_hz=100.0, timeout=0.2, retries=2, originals=str(path))
    pc.set_many(RATES_VALUES)
    sent = pc.sent
    with caplog.at_level(logging.INFO, logger="px4_bridge.params"):
        assert pc.restore() == ["MC_ROLLRATE_I"]
    assert "MC_ROLLRATE_I NOT back: the vehicle has 0, its original is 0.2" in caplog.text
    assert read_originals(str(path))["params"] == {"MC_ROLLRATE_I": pytest.approx(0.2)}
    assert pc.not_restored == {"MC_ROLLRATE_I": (0.0, pytest.approx(0.2))}
    assert _all_back(peer.params, [k for k in OWNED if k != "MC_ROLLRATE_I"]) and peer.params["MC_ROLLRATE_I"] == 0.0
    # the other 7 written back once each; MC_ROLLRATE_I retries + 1 = 3 times (bounded), all lost
    assert pc.sent - sent == 7 + 3 and peer.ep.stats["dropped_rule"] == 3 and peer.param_sets["MC_ROLLRATE_I"] == 1


def test_random_loss_never_claims_a_parameter_back_that_is_not():
    """The issue's reproduction: 50 % loss each way (seed 0). Whatever is lost, after the restore
    every owned parameter is either at its original on the vehicle or still in the file (and
    reported), never dropped from the record while changed."""
    gen = peer_and_link(loss=0.5, seed=0, params=FAST)
    peer, link = next(gen)
    try:
        store = OriginalsStore(None)
        pc = ParamClient(link, rate_hz=100.0, timeout=0.2, retries=3, originals=store)
        try:
            pc.set_many(RATES_VALUES)
        except ParamError:
            pass
        failed = pc.restore()
        left = store.snapshot()
        assert sorted(left) == failed
        for k in OWNED:
            back = _f32(peer.params[k]) == _f32(px4.PARAMS[k].default)
            assert back or k in left, (k, peer.params[k])
        assert os.path.exists(store.path) == bool(left)
    finally:
        gen.close()


def _artefact(dt=0.01):
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=dt, gains=torch.tensor(DEFAULT_GAINS))


def _tasks(n=1, steps=20):
    from metatune_torch.disturbances import WindProfile
    from metatune_torch.tasks import make_tasks
    return make_tasks(["circle_2d"] * n, [1.0] * n, [WindProfile()] * n, steps, dt=0.01, altitude=1.0, size=1.0)


def test_the_backend_restores_a_parameter_whose_confirmation_was_lost(pair, tmp_path):
    """Through ``PX4Backend.fly``: the lost confirmation aborts the flight before arming
    (aborted:params), and the vehicle still gets every parameter back."""
    from px4_bridge.backend import PX4Backend
    peer, link = pair
    peer.drop("out", "PARAM_VALUE", skip=1, param_id="MC_ROLLRATE_P")
    orig = tmp_path / "orig.json"
    backend = PX4Backend(url=link.url, param_rate_hz=100.0, param_timeout=0.3, param_retries=0, truth_rate_hz=0.0,
                         originals_file=str(orig))
    backend.link = link
    try:
        fl = backend.fly(_artefact(), _tasks())
        assert fl.status == ["aborted:params"] and "MC_ROLLRATE_P" in fl.info["aborted"]
        assert peer.param_sets["MC_ROLLRATE_P"] == 2 and not peer.armed
        assert _all_back(peer.params) and not orig.exists() and fl.info["params_left_changed"] == {}
        assert peer.save_conflicts == []
    finally:
        backend.link = None


def _peer_dropping(rule):
    """A peer process (``FAST`` parameters, calibrated time scale) that drops what ``rule`` says
    (``--drop``): ``(time scale, port, process)``."""
    scale = calibrated_time_scale()
    port, proc = peer_process("--rate", "125", "--time-scale", str(scale), "--boot-delay", "0.3", "--duration", "300",
                              "--drop", rule, *[a for k, v in FAST.items() for a in ("--param", f"{k}={v}")])
    return scale, port, proc


def _evaluate_one_cell(port, scale, run, *extra):
    """``evaluate.py backend=px4`` on the peer process at ``port``: one 0.5 s circle per method."""
    return subprocess.run(
        [sys.executable, "evaluate.py", "backend=px4", f"px4.url=udpin:127.0.0.1:{port}",
         f"backend.time_scale={scale}", f"backend.connect_timeout={40.0 * scale}", *extra,
         "backend.param_timeout=0.5", "backend.param_rate_hz=100", "backend.settle_s=0.2",
         "backend.max_late_fraction=2.0", "backend.telemetry_timeout=1.0",
         "backend.truth_rate_hz=0", "grid.speeds=[1.0]", "grid.wind_levels=[0]", "grid.kinds=[circle_2d]",
         "grid.seeds=[0]", "grid.duration=0.5", "grid.cells_per_batch=1", "dt=0.01", "plots=false",
         "progress=false", f"hydra.run.dir={run}"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_evaluate_cli_gives_back_a_parameter_whose_confirmation_was_lost(tmp_path):
    """``evaluate.py backend=px4`` against a peer process that drops exactly the PARAM_VALUE
    confirming the baseline's MC_ROLLRATE_P (param_retries 0, so nothing resends it): the
    baseline flight aborts (aborted:params), the policy flight flies, and the peer holds every
    original at the end, the originals file gone. (evaluate exits 1 here for its own reason:
    the baseline has no flight to compare; it is checked to be that and not a parameter.)"""
    scale, port, proc = _peer_dropping("out,PARAM_VALUE,skip=1,param_id=MC_ROLLRATE_P")
    run = tmp_path / "run"
    try:
        r = _evaluate_one_cell(port, scale, run, "backend.param_retries=0")
        errors = [line for line in r.stderr.splitlines() if "][ERROR]" in line]
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
        assert len(errors) == 2 and "MC_ROLLRATE_P" in errors[0] and "no flight of baseline flew ok" in errors[1], errors
        assert "NOT back" not in r.stderr and "every changed parameter is back" in r.stderr
        with open(run / "flights.csv") as f:
            status = {row["method"]: row["status"] for row in csv.DictReader(f)}
        assert status == {"baseline": "aborted:params", "policy": "ok"}, status
        assert not (run / "px4_params_original.json").exists()
        link = MavLink(f"udpin:127.0.0.1:{port}").connect(30.0)
        try:
            pc = ParamClient(link, timeout=1.0)
            values = {k: pc.get(k) for k in sorted(OWNED)}
        finally:
            link.close()
        assert _all_back(values), values
    finally:
        alive = proc.poll() is None
        stop_process(proc)
        err = proc.stderr.read()
    assert alive, err[-2000:]
    assert "dropped to the companion PARAM_VALUE param_id=MC_ROLLRATE_P (rule 1 of 1)" in err


def test_evaluate_cli_exits_1_when_a_parameter_will_not_go_back(tmp_path):
    """``evaluate.py backend=px4`` against a peer process that drops every PARAM_SET of
    MC_ROLLRATE_I after the first (the bridge's own write lands, none of the restore's): the
    restore reads it back, finds it not at its original, logs it with both values, keeps exactly
    it in the originals file, and evaluate exits 1 naming it, although every flight flew."""
    scale, port, proc = _peer_dropping("in,PARAM_SET,skip=1,count=100000,param_id=MC_ROLLRATE_I")
    run = tmp_path / "run"
    try:
        r = _evaluate_one_cell(port, scale, run, "backend.param_retries=1")
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
        assert "MC_ROLLRATE_I NOT back: the vehicle has 0, its original is 0.2" in r.stderr, r.stderr[-3000:]
        errors = [line for line in r.stderr.splitlines() if "][ERROR]" in line]
        assert "parameters not back on the vehicle: MC_ROLLRATE_I (original 0.2)" in errors[-1], errors
        kept = read_originals(str(run / "px4_params_original.json"))["params"]
        assert kept == {"MC_ROLLRATE_I": pytest.approx(0.2)}, kept
    finally:
        alive = proc.poll() is None
        stop_process(proc)
        err = proc.stderr.read()
    assert alive, err[-2000:]
    assert "dropped from the companion PARAM_SET param_id=MC_ROLLRATE_I" in err, err[-2000:]


# -- 14: the originals file belongs to one vehicle ---------------------------------------------------------
def _write_file(path, params, **ident):
    data = {"format": "px4-bridge-originals/2", "url": None, **PEER_ID, "uid": None, **ident, "params": params}
    path.write_text(json.dumps(data))
    return path


def _restore_cli(path, url, *extra):
    return subprocess.run([sys.executable, "-m", "px4_bridge.restore", str(path), "--url", url, "--timeout", "30",
                           *extra], cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.fixture
def peer_only():
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.1, rate_hz=125.0, params={"MC_ROLLRATE_I": 0.0}).start()
    try:
        yield peer, f"udpin:127.0.0.1:{port}"
    finally:
        peer.stop()


def test_restore_cli_checks_the_board_uid_and_force_overrides_it(peer_only, tmp_path):
    peer, url = peer_only
    other = _write_file(tmp_path / "other.json", {"MC_ROLLRATE_I": 0.2}, uid="00000000000000aa")
    r = _restore_cli(other, url)
    errors = [line for line in r.stderr.splitlines() if "px4_bridge.restore:" in line]
    assert r.returncode == 2 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert str(other) in errors[0] and "uid 00000000000000aa" in errors[0] and f"uid {DEFAULT_UID:016x}" in errors[0]
    assert other.exists() and peer.param_sets == {} and peer.params["MC_ROLLRATE_I"] == 0.0
    r = _restore_cli(other, url, "--force")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "applying it anyway (--force)" in r.stderr and peer.params["MC_ROLLRATE_I"] == pytest.approx(0.2)
    assert not other.exists()
    # the right uid: applied without --force
    peer.params["MC_ROLLRATE_I"] = 0.0
    mine = _write_file(tmp_path / "mine.json", {"MC_ROLLRATE_I": 0.2}, uid=f"{DEFAULT_UID:016x}")
    r = _restore_cli(mine, url)
    assert r.returncode == 0 and peer.params["MC_ROLLRATE_I"] == pytest.approx(0.2) and not mine.exists()


def test_restore_cli_refuses_parameters_the_bridge_does_not_own_and_bad_values(peer_only, tmp_path):
    """The issue's crafted file: COM_OF_LOSS_T=60 and MPC_XY_VEL_MAX=20 for this very vehicle.
    Never written, not even with --force; nor a value that is not finite; out of PX4's range
    only with --force."""
    peer, url = peer_only
    crafted = _write_file(tmp_path / "crafted.json", {"COM_OF_LOSS_T": 60.0, "MPC_XY_VEL_MAX": 20.0,
                                                      "MC_ROLLRATE_I": 0.2})
    for extra in ((), ("--force",)):
        r = _restore_cli(crafted, url, *extra)
        assert r.returncode == 2 and "COM_OF_LOSS_T, MPC_XY_VEL_MAX" in r.stderr and "Traceback" not in r.stderr
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps({"format": "px4-bridge-originals/2", **PEER_ID, "params": {"MC_ROLLRATE_P": float("nan")}}))
    r = _restore_cli(nan, url, "--force")
    assert r.returncode == 2 and "finite" in r.stderr
    wide = _write_file(tmp_path / "wide.json", {"MC_ROLLRATE_P": 0.9})
    r = _restore_cli(wide, url)
    assert r.returncode == 2 and "MC_ROLLRATE_P=0.9 is outside PX4's range [0.01, 0.5]" in r.stderr
    assert peer.param_sets == {} and peer.params["COM_OF_LOSS_T"] == 1.0 and peer.params["MPC_XY_VEL_MAX"] == 12.0
    r = _restore_cli(wide, url, "--force")
    assert r.returncode == 0 and peer.params["MC_ROLLRATE_P"] == pytest.approx(0.9) and not wide.exists()
    r = _restore_cli(wide, url, "--retries", "-1")
    assert r.returncode == 2 and "--retries must be an integer >= 0" in r.stderr


def test_the_bridge_refuses_a_run_dir_file_written_for_another_vehicle(pair, tmp_path):
    """A stale px4_params_original.json of system 7 in the run dir: nothing is written to this
    vehicle (system 1) and the file is kept for the vehicle it belongs to; a file naming
    parameters the bridge does not own is refused the same way."""
    from px4_bridge.backend import PX4Backend
    peer, link = pair
    for params, ident, why in (({"MC_ROLLRATE_P": 0.3}, {"system": 7}, "system 7"),
                               ({"COM_OF_LOSS_T": 60.0, "MPC_XY_VEL_MAX": 20.0}, {}, "does not own")):
        run = tmp_path / why.replace(" ", "_")
        run.mkdir()
        stale = _write_file(run / "px4_params_original.json", params, **ident)
        before = stale.read_text()
        backend = PX4Backend(url=link.url, param_rate_hz=100.0, truth_rate_hz=0.0)
        backend.set_run_dir(str(run))
        backend.link = link
        try:
            with pytest.raises(BackendError, match=why) as e:   # evaluate: one line, exit 2
                backend.fly(_artefact(), _tasks())
            assert str(stale) in str(e.value) and "\n" not in str(e.value)
            assert backend.restore_params() is True  # nothing of it held, nothing written
        finally:
            backend.link = None
        assert stale.read_text() == before and peer.param_sets == {} and not peer.armed
        assert peer.params["COM_OF_LOSS_T"] == 1.0 and peer.params["MC_ROLLRATE_P"] == 0.15


def test_the_file_records_the_vehicle_and_a_later_session_on_it_keeps_the_originals(pair, tmp_path):
    peer, link = pair
    path = tmp_path / "o.json"
    ParamClient(link, rate_hz=100.0, originals=str(path)).set_many(RATES_VALUES)  # "killed": never restored
    data = read_originals(str(path))
    assert data["format"] == "px4-bridge-originals/2" and {k: data[k] for k in PEER_ID} == PEER_ID
    # the bridge's link decodes AUTOPILOT_VERSION (link.WANTED), so the board's uid is recorded
    assert data["uid"] == f"{DEFAULT_UID:016x}"
    pc = ParamClient(link, rate_hz=100.0, originals=str(path))  # same vehicle: accepted
    assert pc.original == data["params"] and pc.restore() == [] and _all_back(peer.params)
    # a recorded uid other than this board's is not this vehicle
    store = OriginalsStore(str(_write_file(tmp_path / "u.json", {"MC_ROLL_P": 7.0}, uid="ff")))
    with pytest.raises(OriginalsRefused, match=r"uid ff\), but the autopilot connected is system 1 component 1 "
                                               rf"\(autopilot 12, type 2, uid {DEFAULT_UID:016x}\);"):
        ParamClient(link, originals=store)
    assert store.snapshot() == {} and (tmp_path / "u.json").exists() and peer.param_sets.get("MC_ROLL_P") is None


def test_a_link_that_decodes_autopilot_version_records_the_board_uid(tmp_path):
    gen = peer_and_link(decode="all", uid=0x1234)
    peer, link = next(gen)
    try:
        path = tmp_path / "o.json"
        ParamClient(link, rate_hz=100.0, originals=str(path)).set("MC_ROLLRATE_P", 0.3)
        assert read_originals(str(path))["uid"] == f"{0x1234:016x}"
        assert ParamClient(link, rate_hz=100.0, originals=str(path)).restore() == [] and not path.exists()
    finally:
        gen.close()


def test_wait_disarmed_needs_a_heartbeat_saying_so(tmp_path):
    gen = peer_and_link(params={"COM_DISARM_PRFLT": -1.0})  # no auto-disarm: it stays armed on the ground
    peer, link = next(gen)
    try:
        pc = ParamClient(link)
        pc.wait_disarmed(3.0)  # disarmed already: the next HEARTBEAT says so
        link.arm()
        assert peer.armed
        with pytest.raises(LinkTimeout, match="disarmed"):
            pc.wait_disarmed(1.5)  # HEARTBEATs come (1 Hz), each saying armed
        link.disarm(force=True)
        n = link.counts["HEARTBEAT"]
        pc.wait_disarmed(5.0)
        assert not peer.armed and link.counts["HEARTBEAT"] > n  # the ack alone was not taken for it
    finally:
        gen.close()
