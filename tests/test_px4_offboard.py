"""px4_bridge.offboard / backend against the PX4-like peer over real UDP on 127.0.0.1:
OFFBOARD entry order, the peer's offboard-loss failsafe, the bridge's safety exits
(telemetry loss -> land, divergence -> hold, Ctrl-C -> land), the Hydra config, and a
closed-loop circle flown through PX4Backend with a position RMSE bound."""
from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import torch

from metatune_torch.artefact import Artefact
from metatune_torch.disturbances import WindProfile
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.online import OnlineController
from metatune_torch.tasks import make_tasks
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import leadin, px4
from px4_bridge.backend import PX4Backend
from px4_bridge.convert import yaw_from_R
from px4_bridge.offboard import Diverged, OffboardConfig, OffboardLoop, OffboardSession, TelemetryLost
from px4_bridge.params import ParamClient
from px4_bridge.peer import Px4Peer
from px4_bridge.testing import calibrated_time_scale, free_udp_port, linked, peer_process, stop_process

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = {"COM_DISARM_LAND": 0.3, "MPC_LAND_SPEED": 1.5}  # quicker touchdown and disarm for tests


def _artefact(dt=0.01):
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=dt, gains=torch.tensor(DEFAULT_GAINS))


@pytest.fixture
def pair():
    port = free_udp_port()
    peer = Px4Peer(port, 0, boot_delay=0.2, rate_hz=125.0, params=FAST).start()
    with linked(peer, port) as link:
        yield peer, link


def _session(link, **cfg):
    cfg = OffboardConfig(**cfg)
    params = ParamClient(link, rate_hz=100.0)
    return OffboardSession(link, cfg, SIH_QUADX, params), cfg, params


def test_entry_order_then_land(pair):
    peer, link = pair
    session, _, _ = _session(link, prestream_s=0.2)
    session.enter()
    assert link.armed and link.mode_name == "OFFBOARD"
    assert session.land("test")
    steps = [h for _, h in peer.history]
    assert steps[:4] == ["first SET_ATTITUDE_TARGET", "mode OFFBOARD", "armed", "mode AUTO.LAND"]
    assert steps[-1].startswith("disarmed") and not peer.armed


def test_peer_failsafe_when_setpoints_stop(pair):
    peer, link = pair
    session, _, _ = _session(link, prestream_s=0.2)
    session.enter()  # its streamer stops here: nothing keeps the offboard signal alive
    link.wait_for(lambda: peer.mode_name == "AUTO.LOITER", 10.0, "offboard-loss failsafe")
    # COM_OF_LOSS_T = 1 s after the last setpoint, in the peer's own (vehicle) time: a loaded
    # machine slows the peer down but does not change this
    t_fs = [t for t, e in peer.events if "offboard signal lost" in e]
    assert t_fs and 1.0 <= t_fs[0] - peer.sp_time <= 1.0 + 2 * peer.dt + 1e-3, (t_fs, peer.sp_time)
    assert peer.armed
    link.disarm()


def _hover_loop(link, params, cfg, position, seconds):
    loop = OffboardLoop(link, _artefact(), cfg, params)
    loop.apply_gains(torch.tensor(DEFAULT_GAINS))
    chunk = leadin.hover(position, yaw_from_R(link.estimate.R), seconds, loop.dt)
    return loop, chunk


def test_bridge_lands_on_telemetry_loss_and_restores_params_later(pair):
    peer, link = pair
    session, cfg, params = _session(link, prestream_s=0.2, command_timeout=0.2, command_retries=2)
    est = link.wait_estimate()
    # the reference 5 cm below ground: the vehicle stays put (and the peer's physics idle)
    loop, chunk = _hover_loop(link, params, cfg, est.p + [0.0, 0.0, 0.05], 4.0)
    session.enter()
    threading.Timer(0.5, peer.mute, kwargs={"downlink": True}).start()
    with pytest.raises(TelemetryLost) as e:
        loop.run(OnlineController(_artefact(), 1), chunk)
    # long before the 4 s chunk's end: counted in ticks, which a loaded machine does not change
    assert loop.ticks < chunk.n - 100 and e.value.action == "AUTO.LAND"
    assert not session.leave(e.value.action, str(e.value))  # the ack cannot come back ...
    assert peer.mode_name == "AUTO.LAND"  # ... but the command got through
    assert params.original  # not restored while the link is down
    peer.mute(downlink=False)
    link.wait_for(lambda: link.heartbeat_age() < 0.5 and link.estimate_age() < 0.1, 30.0, "the link back")
    assert session.restore_params() and peer.params["MC_ROLLRATE_P"] == pytest.approx(0.15)


def test_divergence_commands_hold(pair):
    peer, link = pair
    session, cfg, params = _session(link, prestream_s=0.2)
    est = link.wait_estimate()
    loop, chunk = _hover_loop(link, params, cfg, est.p + [8.0, 0.0, -1.0], 1.0)  # 8 m away: diverged at once
    session.enter()
    with pytest.raises(Diverged, match="position error") as e:
        loop.run(OnlineController(_artefact(), 1), chunk)
    assert e.value.action == "AUTO.LOITER"
    assert session.leave(e.value.action, str(e.value)) and peer.mode_name == "AUTO.LOITER"
    assert peer.params["MC_ROLLRATE_I"] == pytest.approx(0.2)  # restored on the way out
    link.disarm()


def test_ctrl_c_lands_and_restores(pair, monkeypatch):
    peer, link = pair
    # attitude setpoints (type_mask 7) here; the circle below flies rates (128)
    # the late-tick failsafe is switched off here (max_late_fraction > 1): on a loaded machine
    # it could end the flight before the Ctrl-C arrives, and that path has its own test
    backend = PX4Backend(url=link.url, settle_s=0.3, prestream_s=0.2, param_rate_hz=100.0, mode="attitude",
                         max_late_fraction=2.0)
    backend.link = link  # reuse the fixture's connection
    tasks = make_tasks(["circle_2d"], [1.0], [WindProfile()], 600, dt=0.01, altitude=1.0)

    # Ctrl-C as the interpreter delivers it: a KeyboardInterrupt raised in the main thread, in
    # flight and in OFFBOARD. It is raised from the control tick rather than by
    # ``_thread.interrupt_main`` from a watcher thread: that only sets a flag, raised at whatever
    # the main thread runs next, and in two full suites fly() never saw it (it can land in a
    # finaliser, where Python prints and drops it; not pinned down). Raising it in the tick is
    # deterministic and exercises the same handler in fly().
    tick, fired = OffboardLoop._tick, []

    def tick_then_ctrl_c(self, *a, **kw):
        out = tick(self, *a, **kw)
        if not fired and peer.mode_name == "OFFBOARD" and peer.armed and peer.plant.state[2] < -0.3:
            fired.append(time.monotonic())
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(OffboardLoop, "_tick", tick_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        backend.fly(_artefact(), tasks)
    assert fired
    # the landing is commanded, not waited for; the parameters' restore before fly() returns is
    # paced around PX4's autosave (up to 2.5 s), so the peer may be down by then: not asserted
    assert peer.mode_name == "AUTO.LAND"
    assert peer.type_masks.get(px4.TYPE_MASK_ATTITUDE, 0) > 50 and px4.TYPE_MASK_RATES not in peer.type_masks
    assert all(peer.params[k] == pytest.approx(px4.PARAMS[k].default) for k in ("MC_ROLLRATE_P", "MC_YAWRATE_I"))
    backend.link = None


def test_rates_mode_owns_the_yaw_torque_filter_and_gives_it_back(pair, tmp_path, caplog):
    """In rates mode the bridge switches PX4's yaw-torque low-pass off (MC_YAW_TQ_CUTOFF 2 -> 0,
    MC_BAT_SCALE_EN held at 0), its original on disk first, says so in the log, and restores it."""
    import logging
    from px4_bridge.params import read_originals
    peer, link = pair
    assert peer.params["MC_YAW_TQ_CUTOFF"] == 2.0
    path = tmp_path / "o.json"
    params = ParamClient(link, rate_hz=100.0, originals=str(path))
    cfg = OffboardConfig(mode="rates")
    loop = OffboardLoop(link, _artefact(), cfg, params)
    with caplog.at_level(logging.INFO, logger="px4_bridge"):
        values, clamped = loop.apply_gains(torch.tensor(DEFAULT_GAINS))
    assert values["MC_YAW_TQ_CUTOFF"] == 0.0 and peer.params["MC_YAW_TQ_CUTOFF"] == 0.0
    assert peer.params["MC_BAT_SCALE_EN"] == 0.0 and "MC_BAT_SCALE_EN" not in peer.param_sets  # held: not sent
    assert read_originals(str(path))["params"]["MC_YAW_TQ_CUTOFF"] == 2.0
    assert "MC_YAW_TQ_CUTOFF = 0" in caplog.text and "k_Ω,z 0.5 outside" in caplog.text
    assert clamped == ["MC_YAWRATE_P 1.25 -> 0.6"] and peer.params["MC_YAWRATE_P"] == pytest.approx(0.6)
    session = OffboardSession(link, cfg, SIH_QUADX, params)
    assert session.restore_params() and peer.params["MC_YAW_TQ_CUTOFF"] == 2.0 and not path.exists()
    # attitude mode leaves PX4's filter as it is (PX4 closes the yaw loop itself there)
    loop = OffboardLoop(link, _artefact(), OffboardConfig(mode="attitude"), params)
    assert "MC_YAW_TQ_CUTOFF" not in loop.apply_gains(torch.tensor(DEFAULT_GAINS))[0]
    params.restore()


def test_hydra_backend_config_takes_the_url_from_the_px4_block():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    port = free_udp_port()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=["backend=px4", f"px4.url=udpin:127.0.0.1:{port}"])
    assert cfg.backend.url == f"udpin:127.0.0.1:{port}" and cfg.backend._target_ == "px4_bridge.backend.PX4Backend"
    backend = instantiate(cfg.backend)  # no network traffic until fly()
    assert isinstance(backend, PX4Backend) and backend.link is None and backend.url.endswith(str(port))
    assert backend.cfg.mode in ("rates", "attitude")


def _peer_process(scale, *extra):
    """A PX4-like peer in its own process on time scale ``scale`` (``extra``: more options)."""
    return peer_process("--rate", "125", "--time-scale", str(scale), "--boot-delay", "0.3", "--duration", "60",
                        "--est-bias", "0.05", "-0.03", "0.0", *[a for k, v in FAST.items() for a in ("--param", f"{k}={v}")],
                        *extra)


def _fly_slowing_down(tmp_path, tasks, peer_args=(), **backend_kw):
    """Fly ``tasks`` on a peer process. The flight's deadlines are in vehicle time, and vehicle
    time is slowed down until the machine keeps the schedule: the first try runs at the time
    scale measured now (``testing.calibrated_time_scale``); a try the bridge itself reports as
    not kept up (``aborted:late_ticks``, ``aborted:link`` from telemetry starved past its
    timeout, or over 30 % of its ticks late) is the machine's doing, not the controller's, and
    is flown again at half the scale (at most 3 tries; a crash is never retried). Returns
    ``(log, tries)``; the PX4 parameters are checked restored after each try."""
    scale = calibrated_time_scale()
    tries = []
    for _ in range(3):
        port, proc = _peer_process(scale, *peer_args)
        backend = PX4Backend(url=f"udpin:127.0.0.1:{port}", time_scale=scale, connect_timeout=40.0 * scale,
                             settle_s=0.3, prestream_s=0.3, mode="rates", originals_file=str(tmp_path / "o.json"),
                             **backend_kw)
        try:
            log = backend.fly(_artefact(), tasks)
            link = backend.link
            assert not link.armed and link.mode_name == "AUTO.LAND"
            assert ParamClient(link).get("MC_ROLLRATE_P") == pytest.approx(0.15)  # restored
            assert ParamClient(link).get("MC_YAW_TQ_CUTOFF") == pytest.approx(2.0)  # PX4's yaw filter is back
        finally:
            backend.close()
            alive = proc.poll() is None
            stop_process(proc)
        assert alive, proc.stderr.read() if proc.stderr else ""
        info = log.info
        tries.append((scale, log.status[0], info["aborted"], info["overruns"], info["ticks"]))
        # an aborted flight (late ticks, or telemetry starved past its timeout against this
        # local peer) is the machine's doing, not the controller's: fly again, slower
        if not log.status[0].startswith("aborted:") and info["overruns"] < 0.3 * info["ticks"]:
            return log, tries
        scale /= 2.0
    pytest.fail(f"the machine did not keep the companion loop's schedule at any time scale: {tries}")


def test_closed_loop_circle_through_px4_backend(tmp_path):
    """A 2 m/s circle, rates mode, flown through PX4Backend on the peer in its own process
    (``_fly_slowing_down``); the tracking assertions apply to a flight that kept its
    schedule, so they do not depend on the load."""
    tasks = make_tasks(["circle_2d"], [2.0], [WindProfile()], 500, dt=0.01, altitude=1.0, size=2.0)
    log, tries = _fly_slowing_down(tmp_path, tasks)
    info = log.info
    assert log.status == ["ok"] and not bool(log.crashed[0]) and info["aborted"] is None, tries
    assert info["truth_source"] == "hil_state_quaternion"
    assert info["mc_params"]["MC_YAW_TQ_CUTOFF"] == 0.0  # flown without PX4's yaw torque filter
    rmse_truth, rmse_est = info["rmse_truth"][0], info["rmse_est"][0]
    timing = (info["overruns"], info["ticks"], info["tick_late_ms"], tries)
    assert rmse_truth < 0.35 and rmse_est < 0.4, (rmse_truth, rmse_est, timing)
    # the peer's estimate is biased by 5.8 cm: the two errors must differ, truth is the real one
    assert 0.03 < info["est_truth_gap_rmse"][0] < 0.12
    assert torch.isfinite(log.pos).all() and log.gains.shape == (1, 500, 18)
    assert np.allclose(log.gains[0, :, 6:9].numpy(), np.asarray(DEFAULT_GAINS[6:9]))
    assert not (tmp_path / "o.json").exists()  # every parameter given back


def test_clock_stops_are_waited_out_not_coasted_through(tmp_path):
    """The peer's clock stands still for 0.12 s every 1.5 s of vehicle time, as PX4 SITL's
    lockstep clock did when starved of CPU. Paced by the vehicle's clock (the default), the
    companion waits each stop out: no tick ever coasts and no resync is needed. Paced by the
    bridge's clock it runs on: the estimate goes stale, the ESO coasts and is resynced."""
    tasks = make_tasks(["circle_2d"], [2.0], [WindProfile()], 500, dt=0.01, altitude=1.0, size=2.0)
    stops = [a for t in np.arange(2.0, 40.0, 1.5) for a in ("--clock-stop", f"{t:.2f}", "0.12")]
    log, tries = _fly_slowing_down(tmp_path, tasks, stops)
    info = log.info
    assert log.status == ["ok"], tries
    assert info["coasted_ticks"] == 0 and info["resyncs"] == 0, (info["coasted_ticks"], tries)
    assert info["rmse_est"][0] < 0.4, (info["rmse_est"], tries)
    log_b, tries_b = _fly_slowing_down(tmp_path, tasks, stops, pace="bridge")
    assert log_b.info["coasted_ticks"] > 0 and log_b.info["resyncs"] > 0, tries_b


def test_first_gains_of_a_policy_artefact():
    from metatune_torch.policy import GainPolicy
    from px4_bridge.telemetry import StateSample

    art = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.01, policy=GainPolicy().double())
    tasks = make_tasks(["circle_2d"], [2.0], [WindProfile()], 10, dt=0.01)
    est = StateSample(0.0, 0.0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), "test")
    g = PX4Backend()._first_gains(art, est, tasks)  # no network: the constructor does no I/O
    assert g.shape == (18,) and torch.allclose(g, torch.tensor(DEFAULT_GAINS, dtype=g.dtype), rtol=0.05)
