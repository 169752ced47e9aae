"""Which autopilot a link is connected to: what an originals file records and is checked against.

An originals file (``params.OriginalsStore``) must only ever be applied to the vehicle it
was read from. :class:`VehicleIdentity` holds what MAVLink tells about that vehicle:

* ``system`` / ``component``: the autopilot's MAVLink ids (HEARTBEAT source; PX4's
  ``MAV_SYS_ID``, 1 by default, so every stock PX4 is system 1);
* ``autopilot`` / ``vehicle_type``: HEARTBEAT ``autopilot`` (MAV_AUTOPILOT, 12 = PX4) and
  ``type`` (MAV_TYPE, 2 = quadrotor);
* ``uid``: the board's unique id from AUTOPILOT_VERSION (``uid2`` as hex where non-zero,
  else ``uid``; None where the vehicle did not say, or the link drops the message: the
  bridge's ``udpin:`` link decodes only ``link.WANTED``, which lacks AUTOPILOT_VERSION).

A recorded identity :meth:`~VehicleIdentity.matches` a connected one when every field it
records is equal; a recorded ``uid`` the connected vehicle does not confirm (it gave none)
is a mismatch, since nothing then tells the two boards apart.
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Optional

from pymavlink import mavutil

from . import link as _link
from .link import LinkError, M

log = logging.getLogger(__name__)

AUTOPILOT_VERSION_ID = 148
FIELDS = ("system", "component", "autopilot", "vehicle_type", "uid")


@dataclass(frozen=True)
class VehicleIdentity:
    system: Optional[int] = None
    component: Optional[int] = None
    autopilot: Optional[int] = None       # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    vehicle_type: Optional[int] = None    # HEARTBEAT.type (MAV_TYPE)
    uid: Optional[str] = None             # AUTOPILOT_VERSION uid2 / uid, hex

    @property
    def known(self) -> bool:
        return self.system is not None and self.component is not None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VehicleIdentity":
        """The identity recorded in an originals file's fields (missing ones None);
        ``ValueError`` for a field of the wrong type."""
        out = {}
        for k in FIELDS:
            v = d.get(k)
            if v is None:
                out[k] = None
            elif k == "uid":
                if not isinstance(v, str) or not v:
                    raise ValueError(f"uid must be a hex string, got {v!r}")
                out[k] = v.lower()
            elif isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                raise ValueError(f"{k} must be an integer in [0, 255], got {v!r}")
            else:
                out[k] = v
        return cls(**out)

    def mismatches(self, connected: "VehicleIdentity") -> list:
        """The fields this (recorded) identity has that ``connected`` does not confirm."""
        return [k for k in FIELDS if getattr(self, k) is not None and getattr(connected, k) != getattr(self, k)]

    def matches(self, connected: "VehicleIdentity") -> bool:
        return self.known and not self.mismatches(connected)

    def describe(self) -> str:
        if not self.known:
            return "an unknown vehicle (no system/component recorded)"
        s = f"system {self.system} component {self.component}"
        extra = [f"autopilot {self.autopilot}" if self.autopilot is not None else "",
                 f"type {self.vehicle_type}" if self.vehicle_type is not None else "",
                 f"uid {self.uid}" if self.uid is not None else ""]
        extra = [e for e in extra if e]
        return s + (f" ({', '.join(extra)})" if extra else "")


def receives_autopilot_version(link) -> bool:
    """Whether ``link`` decodes AUTOPILOT_VERSION (a ``udpin:`` link with ``decode="used"``
    drops every type not in ``link.WANTED`` on its header)."""
    if getattr(link, "decode", "all") == "all" or AUTOPILOT_VERSION_ID in _link.WANTED:
        return True
    conn = link.conn
    return not (isinstance(conn, mavutil.mavudp) and conn.udp_server)


def _uid(msg) -> Optional[str]:
    uid2 = bytes(getattr(msg, "uid2", b"") or b"")
    if any(uid2):
        return uid2.hex()
    uid = int(getattr(msg, "uid", 0) or 0)
    return f"{uid:016x}" if uid else None


def identify(link, want_uid: bool = True, timeout: float = 0.5, retries: int = 1) -> VehicleIdentity:
    """The identity of the autopilot ``link`` is locked onto (connected). ``want_uid``: ask
    for AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE, ``retries`` + 1 tries of ``timeout``
    vehicle s) where the link can receive it; no answer leaves ``uid`` None."""
    with link._cv:
        hb = link._last.get("HEARTBEAT")
        n0 = link.counts.get("AUTOPILOT_VERSION", 0)
    ident = dict(system=link.target_system, component=link.target_component,
                 autopilot=None if hb is None else int(hb.autopilot), vehicle_type=None if hb is None else int(hb.type))
    if want_uid and receives_autopilot_version(link):
        try:
            link.command_long(M.MAV_CMD_REQUEST_MESSAGE, (AUTOPILOT_VERSION_ID,), timeout=timeout, retries=retries,
                              what="REQUEST_MESSAGE(AUTOPILOT_VERSION)")
            msg = link.wait_for(lambda: link.counts.get("AUTOPILOT_VERSION", 0) > n0 and
                                link._last.get("AUTOPILOT_VERSION"), timeout, "AUTOPILOT_VERSION")
            ident["uid"] = _uid(msg)
        except LinkError as e:
            log.debug("no AUTOPILOT_VERSION from system %s: %s", link.target_system, e)
    return VehicleIdentity(**ident)
