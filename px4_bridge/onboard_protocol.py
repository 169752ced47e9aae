"""What the companion and the ``metatune_onboard`` PX4 module say to each other (issue 23).

In onboard mode the tuned ESO + geometric controller runs *inside PX4*, as C++ generated from
the torch modules (``metatune_torch.step_codegen``), in the module of ``onboard_px4/``. The
companion sends it a reference and gains, and reads back its estimate; this file is the one
definition of those messages, for the bridge, the in-repo peer and the tests (the C++ side
spells the same offsets in ``onboard_px4/src/metatune_onboard/MetatuneOnboard.hpp``).

Carrier: MAVLink ``DEBUG_FLOAT_ARRAY`` (id 350): ``time_usec`` (uint64), ``name`` (char[10]),
``array_id`` (uint16), ``data`` (58 float32). Why this message:

* PX4 v1.16's MAVLink receiver already decodes it, on every board that is not flash-constrained;
  the SITL patch ``px4-v1.16.0-metatune-in.patch`` only routes the ones named ``mt_*`` to the
  module's own queued uORB topic ``metatune_in`` (16 deep: reference messages come in bursts,
  which a 1-deep topic would overwrite), with ``time_usec`` kept. Without the routing they would
  land on ``debug_array``, whose outgoing stream would echo them back over the module's state.
* 58 floats hold two reference samples (2 × 25) or the 18 gains with their metadata, and
  ``time_usec`` stamps each message with the PX4 time it applies from, in PX4's own clock.
* Alternatives considered: ``SET_ACTUATOR_CONTROL_TARGET`` is gone from PX4 since v1.14;
  ``PARAM_SET`` confirms one float at a time (18 gains × 20 Hz is far beyond its pace,
  ``param_pacing.py``); ``NAMED_VALUE_FLOAT`` carries one float; a custom dialect message would
  need a custom pymavlink and a custom PX4 dialect on both ends.

Messages, companion -> module (``time_usec`` in µs of PX4's boot clock, ``hrt_absolute_time``):

``mt_ref``   reference samples, sent ahead. ``time_usec`` = time of sample 0, sample 1 is
             ``dt`` later. data[0] = number of samples (1 or 2), data[1] = the step's digest,
             data[2:27] sample 0, data[27:52] sample 1 (``layout.py``'s reference ``r``, 25).
``mt_gains`` gains that apply from ``time_usec`` (0: at once). data[0] = flags
             (:data:`GAINS_STREAM`: a policy's stream, stale ``data[21]`` ms after the last one
             applied; else fixed gains, never stale), data[1] = digest, data[2:20] the 18 gains
             (``layout.py``: theta then psi), data[20] = 0 (spare), data[21] = the stream's
             timeout in ms.
``mt_stop``  end of the flight: the module stops flying at once and forgets its estimate,
             reference and gains (back to ``IDLE``: the next flight starts afresh). It commands
             no mode: the companion hands over itself (setpoints, then LAND / LOITER); a mode
             command from the module could arrive after the companion's and undo it.

Module -> companion, on ``debug_array`` (PX4's stock ``DEBUG_FLOAT_ARRAY`` stream, which PX4
v1.16's onboard link sends at 10 Hz by default; the bridge asks for more with SET_MESSAGE_INTERVAL):

``mt_state`` every control tick (the stream sends the latest at its own rate). ``time_usec`` =
             the tick's PX4 time; ``array_id`` = the module's :data:`STATES` index; data[0:28]
             the estimate x̂, data[28:32] the command u (f N, τ N·m), data[32] = ticks flown since
             engaging, data[33] = ms of reference ahead of this tick (newest sample − now),
             data[34] = ms since the gains in use arrived, data[35] = the module's digest,
             data[36] = fall-backs since start, data[37:52] the measurement y it used (15),
             data[52] = ms from the stamp of the gains in use to their receipt by PX4 (the
             stream's latency: NaN for gains stamped 0), data[53] = their ``array_id``.

The module's states (``array_id`` of ``mt_state``):

``IDLE``      missing gains, reference or a valid estimate; publishes nothing to PX4.
``READY``     fresh gains and a reference that covers this tick, digest matching: it publishes
              ``offboard_control_mode`` (thrust_and_torque) so that PX4 may enter OFFBOARD.
``ENGAGED``   armed, OFFBOARD, PX4's rate controller standing aside: it flies (ESO from
              ``initial`` on the first tick, then ``mt_step``), publishing
              ``vehicle_thrust_setpoint`` / ``vehicle_torque_setpoint`` each tick.
``FALLBACK``  the reference ran out (no sample newer than ``ref_timeout``), or a policy's gains
              went stale: it commanded AUTO.LOITER (or AUTO.LAND, its ``-l`` option) and stopped
              publishing; latched until ``mt_stop``.
``DIVERGED``  a non-finite estimate or command: as FALLBACK, always AUTO.LAND.
``REFUSED``   gains or reference with another digest than the built step's: it never engages
              (the PX4 build is for other modules than the artefact's; rebuild it).

The digest (:func:`digest`) is 24 bits of SHA-256 over the generated step (header and
source) and the module's configuration header, so an integer a float32 holds exactly.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Optional

import numpy as np

from metatune_torch import layout as L

MSG_ID = 350                      # DEBUG_FLOAT_ARRAY
DATA = 58
NAME_REF, NAME_GAINS, NAME_STOP, NAME_STATE = "mt_ref", "mt_gains", "mt_stop", "mt_state"
STATES = ("IDLE", "READY", "ENGAGED", "FALLBACK", "DIVERGED", "REFUSED")
GAINS_STREAM = 1                  # mt_gains flag: a policy's stream (stale after its timeout)
RING = 64                         # reference samples the module holds (MetatuneOnboard.hpp RING)

# offsets in data[]
REF_N, REF_DIGEST, REF_S0, REF_S1 = 0, 1, slice(2, 2 + L.REF_DIM), slice(2 + L.REF_DIM, 2 + 2 * L.REF_DIM)
GAINS_FLAGS, GAINS_DIGEST, GAINS_G, GAINS_TIMEOUT_MS = 0, 1, slice(2, 2 + L.GAIN_DIM), 21
ST_XH, ST_U = slice(0, L.XH_DIM), slice(L.XH_DIM, L.XH_DIM + L.U_DIM)
ST_TICKS, ST_REF_AHEAD_MS, ST_GAINS_AGE_MS, ST_DIGEST, ST_FALLBACKS = 32, 33, 34, 35, 36
ST_Y = slice(37, 37 + L.Y_DIM)
ST_GAINS_LATENCY_MS, ST_GAINS_SEQ = 52, 53
assert REF_S1.stop <= DATA and GAINS_TIMEOUT_MS < DATA and ST_GAINS_SEQ < DATA


def digest(*texts: str) -> int:
    """24-bit digest of the generated texts (exact in a float32)."""
    h = hashlib.sha256("\0".join(texts).encode()).digest()
    return int.from_bytes(h[:3], "big")


def _data(values) -> list:
    d = np.zeros(DATA, dtype=np.float32)
    for where, v in values:
        d[where] = v
    if not np.isfinite(d).all():
        raise ValueError("a non-finite value in a message to the onboard module")
    return d.tolist()


def _name(name: str) -> bytes:
    return name.encode()


def ref_message(mav, t_us: int, samples, dig: int, seq: int):
    """``mt_ref`` for 1 or 2 consecutive reference samples ((n, 25) array), the first at PX4
    time ``t_us``."""
    s = np.asarray(samples, dtype=np.float64).reshape(-1, L.REF_DIM)
    if s.shape[0] not in (1, 2):
        raise ValueError(f"an mt_ref carries 1 or 2 samples, got {s.shape[0]}")
    vals = [(REF_N, s.shape[0]), (REF_DIGEST, dig), (REF_S0, s[0])]
    if s.shape[0] == 2:
        vals.append((REF_S1, s[1]))
    return mav.debug_float_array_encode(int(t_us), _name(NAME_REF), seq & 0xFFFF, _data(vals))


def gains_message(mav, t_us: int, gains, dig: int, seq: int, stream: bool = False, timeout_ms: float = 0.0):
    """``mt_gains``: the 18 gains, applied from PX4 time ``t_us`` (0: at once); ``stream``: a
    policy's stream, stale ``timeout_ms`` after the last one applied."""
    g = np.asarray(gains, dtype=np.float64).reshape(L.GAIN_DIM)
    if stream and not timeout_ms > 0:
        raise ValueError("a gain stream needs its timeout (ms > 0)")
    vals = [(GAINS_FLAGS, GAINS_STREAM if stream else 0), (GAINS_DIGEST, dig), (GAINS_G, g),
            (GAINS_TIMEOUT_MS, timeout_ms)]
    return mav.debug_float_array_encode(int(t_us), _name(NAME_GAINS), seq & 0xFFFF, _data(vals))


def stop_message(mav, seq: int = 0):
    return mav.debug_float_array_encode(0, _name(NAME_STOP), seq & 0xFFFF, [0.0] * DATA)


def state_message(mav, t_us: int, state: str, xh, u, ticks: int, ref_ahead_ms: float, gains_age_ms: float,
                  dig: int, fallbacks: int, y, gains_latency_ms: float = float("nan"), gains_seq: int = 0):
    """``mt_state`` as the module sends it (the peer's side)."""
    vals = [(ST_XH, np.asarray(xh).reshape(-1)), (ST_U, np.asarray(u).reshape(-1)), (ST_TICKS, ticks),
            (ST_REF_AHEAD_MS, ref_ahead_ms), (ST_GAINS_AGE_MS, gains_age_ms), (ST_DIGEST, dig),
            (ST_FALLBACKS, fallbacks), (ST_Y, np.asarray(y).reshape(-1)), (ST_GAINS_LATENCY_MS, gains_latency_ms),
            (ST_GAINS_SEQ, gains_seq)]
    d = np.zeros(DATA, dtype=np.float32)
    for where, v in vals:
        d[where] = v  # NaN allowed: a diverged module reports what it has
    return mav.debug_float_array_encode(int(t_us), _name(NAME_STATE), STATES.index(state), d.tolist())


def name_of(m) -> str:
    n = m.name
    if isinstance(n, (bytes, bytearray)):
        n = n.split(b"\0", 1)[0].decode(errors="replace")
    return n.split("\0", 1)[0]


@dataclass
class ModuleState:
    """One decoded ``mt_state``; times in PX4 µs / ms."""

    t_us: int
    state: str
    xh: np.ndarray
    u: np.ndarray
    ticks: int
    ref_ahead_ms: float
    gains_age_ms: float
    digest: int
    fallbacks: int
    y: np.ndarray
    gains_latency_ms: float
    gains_seq: int


def decode_state(m) -> Optional[ModuleState]:
    """The :class:`ModuleState` of a DEBUG_FLOAT_ARRAY, or None where it is not an ``mt_state``."""
    if name_of(m) != NAME_STATE:
        return None
    d = np.asarray(m.data, dtype=np.float64)
    sid = int(m.array_id)
    return ModuleState(int(m.time_usec), STATES[sid] if 0 <= sid < len(STATES) else f"unknown({sid})",
                       d[ST_XH].copy(), d[ST_U].copy(), int(d[ST_TICKS]), float(d[ST_REF_AHEAD_MS]),
                       float(d[ST_GAINS_AGE_MS]), int(d[ST_DIGEST]), int(d[ST_FALLBACKS]), d[ST_Y].copy(),
                       float(d[ST_GAINS_LATENCY_MS]), int(d[ST_GAINS_SEQ]))
