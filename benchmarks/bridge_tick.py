"""Per-tick cost of the companion loop the PX4 bridge runs (issue 16).

Prints median / p90 / p99 milliseconds per tick of

* ``OnlineController.step`` (ESO + controller + gains) for a fixed-gain artefact and a
  policy artefact (the policy re-evaluated every ``period_steps`` ticks, as flown);
* the whole ``OffboardLoop._tick`` (estimate extrapolation, the step, the divergence checks,
  the setpoint conversion and the SET_ATTITUDE_TARGET encoding) against a stand-in link,
  as ``tests/test_bridge_coasting.py`` drives it, in rates mode;

each with the torch modules (``engine=torch``) and the C++ step generated from them
(``engine=cpp``, ``metatune_torch.step_codegen``, float64, called through ctypes), on a 4 m/s
circle flown on the evaluation plant (the plant's step is not timed); and the companion's tick
in onboard mode (``OnboardLoop._tick``: the loop itself runs in PX4's module, the companion
streams the reference and the gains and runs a policy's MLP at its 20 Hz). Then the cost of
decoding one second of PX4 v1.16's offboard-link telemetry
(``px4_bridge.peer.telemetry.PX4_STREAMS``: ~29 types, ~520 messages/s) in pymavlink,
everything vs only what the bridge uses (``link.WANTED``, the link's pre-parse filter). The
last line puts the engines' median tick costs side by side, in µs.

    python benchmarks/bridge_tick.py [--ticks 2000] [--engines torch,cpp]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from metatune_torch import layout as L  # noqa: E402
from metatune_torch.artefact import Artefact  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop, loop_settings  # noqa: E402
from metatune_torch.disturbances import WindProfile  # noqa: E402
from metatune_torch.evaluation.plant import EvalPlant, PlantParams  # noqa: E402
from metatune_torch.gains import DEFAULT_GAINS  # noqa: E402
from metatune_torch.online import OnlineController  # noqa: E402
from metatune_torch.policy import GainPolicy  # noqa: E402
from metatune_torch.tasks import make_tasks  # noqa: E402
from metatune_torch.vehicles import SIH_QUADX  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from px4_bridge import leadin  # noqa: E402
from px4_bridge.offboard import OffboardConfig, OffboardLoop  # noqa: E402
from px4_bridge.telemetry import StateSample  # noqa: E402

DT = 0.005


class _Link:
    """What ``OffboardLoop._tick`` reads from a ``MavLink``; sends are encoded (pymavlink
    pack, as ``MavLink.send`` does) and dropped."""

    mode_name, armed, truth = "OFFBOARD", True, None

    def __init__(self):
        self.estimate, self.sent = None, 0
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def heartbeat_age(self):
        return 0.0

    clock = None

    def add_listener(self, fn):
        pass

    def remove_listener(self, fn):
        pass

    def send_message(self, msg):
        msg.pack(self.mav)
        self.sent += 1

    def send_attitude_target(self, type_mask, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust=0.0):
        self.mav.set_attitude_target_encode(0, 1, 1, int(type_mask), [float(c) for c in q], float(rates[0]),
                                            float(rates[1]), float(rates[2]), float(thrust)).pack(self.mav)
        self.sent += 1


def artefacts():
    settings = loop_settings(ClosedLoop.default(SIH_QUADX, DT))  # as trained now: ESO saturation, limits
    fixed = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS), loop=settings)
    torch.manual_seed(0)
    policy = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=DT, policy=GainPolicy().double(),
                      loop=dict(settings, rate_limit=0.05))
    return {"fixed": fixed, "policy": policy}


def _circle(n: int):
    """``(plant, link, chunk)``: an ``n``-tick 4 m/s circle on the evaluation plant."""
    tasks = make_tasks(["circle_2d"], [4.0], [WindProfile()], n, dt=DT)
    plant = EvalPlant(SIH_QUADX, PlantParams(physics_dt=DT, latency=0.0), 1)
    plant.reset(tasks.x0[:, :L.X_BODY_DIM])
    return plant, _Link(), leadin.Chunk(tasks.ref[0], tasks.task_features[0], None, "circle")


def _measure(plant, link, t):
    """The plant's state at ``t`` as the link's estimate."""
    x = plant.state[0].numpy()
    link.estimate = StateSample(t, t, x[0:3].copy(), x[3:6].copy(), x[6:15].reshape(3, 3).copy(), x[15:18].copy(),
                                "bench")


def fly(art, engine: str, n: int, whole_tick: bool):
    """Per-tick seconds of ``ctl.step`` (or of ``loop._tick``) over an ``n``-tick circle."""
    plant, link, chunk = _circle(n)
    loop = OffboardLoop(link, art, OffboardConfig(), params=None)
    loop.rate_gain = np.full(3, 0.4)
    ctl = OnlineController(art, 1, engine=engine)
    zero = torch.zeros(1, 6, dtype=torch.float64)
    out = np.empty(n)
    for k in range(n):
        t = k * DT
        _measure(plant, link, t)
        if whole_tick:
            t0 = time.perf_counter()
            loop._tick(ctl, chunk, k, t, t, None)
            out[k] = time.perf_counter() - t0
        else:
            y = torch.as_tensor(link.estimate.y())[None]
            r, f = chunk.ref[k:k + 1], chunk.task_k[k:k + 1]
            t0 = time.perf_counter()
            ctl.step(y, r, f)
            out[k] = time.perf_counter() - t0
        plant.step(ctl.u, zero, DT)
    return out[n // 10:]  # without the warm-up


def fly_onboard(art, n: int):
    """Per-tick seconds of ``OnboardLoop._tick`` (backend.mode=onboard: the loop runs in PX4; the
    companion streams the reference pair and the gains, and a policy's MLP runs every
    ``period_steps`` ticks on the module's reported estimate) on the same circle, flown here by
    the torch modules standing in for the module (their cost is not timed)."""
    from px4_bridge import onboard_protocol as proto
    from px4_bridge.onboard_loop import OnboardLoop

    plant, link, chunk = _circle(n)
    loop = OnboardLoop(link, art, OffboardConfig(mode="onboard"), params=None)
    loop.set_plan([(chunk, 0)], art, art, n)
    module = OnlineController(art, 1, engine="cpp")   # what the module computes, untimed
    ctl = OnlineController(art, 1, n_steps=n)         # the companion's gain source
    zero = torch.zeros(1, 6, dtype=torch.float64)
    out = np.empty(n)
    for k in range(n):
        t = k * DT
        _measure(plant, link, t)
        y = torch.as_tensor(link.estimate.y())[None]
        u = module.step(y, chunk.ref[k:k + 1], chunk.task_k[k:k + 1])
        loop.watch.state = proto.ModuleState(int(t * 1e6), "ENGAGED", module.xh[0].numpy(), u[0].numpy(), k, 100.0,
                                             1.0, loop.digest, 0, y[0].numpy(), 2.0, k)
        t0 = time.perf_counter()
        loop._tick(ctl, chunk, k, t, t, None)
        out[k] = time.perf_counter() - t0
        plant.step(u, zero, DT)
    return out[n // 10:]


def telemetry_decode(seconds: float = 2.0):
    """CPU seconds per second of PX4's offboard telemetry: decoding everything, and decoding
    only the types the bridge uses (the rest dropped on the header)."""
    from px4_bridge.link import WANTED, keep_wanted
    from px4_bridge.peer.telemetry import sample_stream

    bufs = sample_stream(seconds)
    n_msgs = sum(len(b) for b in bufs)  # messages (one per datagram here)
    datagrams = [b"".join(b) for b in bufs]
    res = {}
    for name, filt in (("all", False), ("wanted", True)):
        dec = mav.MAVLink(None)
        dec.robust_parsing = True
        t0 = time.perf_counter()
        got = 0
        for d in datagrams:
            if filt:
                d = keep_wanted(d, WANTED)
            got += len(dec.parse_buffer(d) or ())
        res[name] = ((time.perf_counter() - t0) / seconds, got / seconds)
    return n_msgs / seconds, res


def fmt(a):
    ms = np.asarray(a) * 1e3
    return f"median {np.median(ms):.3f}  p90 {np.percentile(ms, 90):.3f}  p99 {np.percentile(ms, 99):.3f} ms"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--engines", default="torch,cpp")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    arts = artefacts()
    medians = {}  # (engine, artefact, what) -> median µs
    for engine in a.engines.split(","):
        for name, art in arts.items():
            for what, whole in (("step", False), ("tick", True)):
                t = fly(art, engine, a.ticks, whole)
                medians[engine, name, what] = float(np.median(t)) * 1e6
                label = "OffboardLoop._tick   " if whole else "OnlineController.step"
                print(f"{engine:5s} {name:6s} {label}  {fmt(t)}")
    for name, art in arts.items():
        t = fly_onboard(art, a.ticks)
        medians["onboard", name, "tick"] = float(np.median(t)) * 1e6
        print(f"onbrd {name:6s} OnboardLoop._tick    {fmt(t)}")
    try:
        rate, res = telemetry_decode()
    except ImportError as e:  # before the link's filter existed
        print(f"telemetry decode: not measured ({e})")
    else:
        for k, (cpu, got) in res.items():
            print(f"telemetry decode ({k:6s}): {rate:.0f} msg/s in, {got:.0f} decoded/s, {cpu * 100:.1f} % of a core")
    parts = []
    for name in arts:
        for what in ("step", "tick"):
            cells = " / ".join(f"{e} {medians[e, name, what]:.0f}" for e in a.engines.split(","))
            parts.append(f"{name} {what} {cells}")
    print("median µs (" + " vs ".join(a.engines.split(",")) + "): " + "; ".join(parts))
    print("onboard mode, the companion's tick (the loop runs in PX4), median µs: " +
          "; ".join(f"{name} {medians['onboard', name, 'tick']:.0f}" for name in arts))


if __name__ == "__main__":
    main()
