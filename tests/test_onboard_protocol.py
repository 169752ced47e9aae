"""The onboard mode's messages (``px4_bridge.onboard_protocol``) and the module tree written for
a PX4 build (``python -m px4_bridge.onboard_build``): layouts survive a MAVLink round trip, the
C++ module spells the same offsets as the Python protocol, the digest follows the loop (not
the gains), and the CLI writes a tree a second run leaves untouched."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from metatune_torch import layout as L  # noqa: E402
from metatune_torch.artefact import Artefact  # noqa: E402
from metatune_torch.gains import DEFAULT_GAINS  # noqa: E402
from metatune_torch.step_codegen import compiler_available  # noqa: E402
from metatune_torch.vehicles import SIH_QUADX, X500  # noqa: E402
from px4_bridge import onboard_build, onboard_protocol as proto  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CPP = ROOT / "px4_bridge" / "onboard_px4" / "src" / "metatune_onboard" / "MetatuneOnboard.cpp"


def _roundtrip(msg):
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = msg.pack(m)
    out = mav.MAVLink(None).parse_char(buf)
    assert out is not None and out.get_type() == "DEBUG_FLOAT_ARRAY"
    return out


def _art(vehicle=SIH_QUADX, dt=0.005, gains=DEFAULT_GAINS):
    return Artefact(mode="adj_fixed", vehicle=vehicle, dt=dt, gains=torch.tensor(gains, dtype=torch.float64))


def test_reference_and_gains_messages_keep_their_layout():
    enc = mav.MAVLink(None)
    g = np.random.default_rng(0)
    s = g.normal(0, 1, (2, L.REF_DIM))
    m = _roundtrip(proto.ref_message(enc, 123_456_789_000, s, 5891718, 70000))
    d = np.asarray(m.data)
    assert proto.name_of(m) == proto.NAME_REF and m.time_usec == 123_456_789_000 and m.array_id == 70000 & 0xFFFF
    assert d[proto.REF_N] == 2 and int(d[proto.REF_DIGEST]) == 5891718
    np.testing.assert_allclose(d[proto.REF_S0], s[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(d[proto.REF_S1], s[1], rtol=1e-6, atol=1e-6)
    gains = np.asarray(DEFAULT_GAINS)
    m = _roundtrip(proto.gains_message(enc, 0, gains, 42, 3, stream=True, timeout_ms=250.0))
    d = np.asarray(m.data)
    assert proto.name_of(m) == proto.NAME_GAINS and d[proto.GAINS_FLAGS] == proto.GAINS_STREAM
    assert d[proto.GAINS_TIMEOUT_MS] == 250.0 and int(d[proto.GAINS_DIGEST]) == 42
    np.testing.assert_allclose(d[proto.GAINS_G], gains, rtol=1e-6)
    with pytest.raises(ValueError, match="timeout"):
        proto.gains_message(enc, 0, gains, 42, 3, stream=True)
    with pytest.raises(ValueError, match="non-finite"):
        proto.ref_message(enc, 0, np.full((1, L.REF_DIM), np.nan), 1, 0)
    with pytest.raises(ValueError, match="1 or 2"):
        proto.ref_message(enc, 0, np.zeros((3, L.REF_DIM)), 1, 0)


def test_module_state_round_trip():
    enc = mav.MAVLink(None)
    g = np.random.default_rng(1)
    xh, u, y = g.normal(0, 1, L.XH_DIM), g.normal(0, 1, L.U_DIM), g.normal(0, 1, L.Y_DIM)
    m = _roundtrip(proto.state_message(enc, 5_000_000, "ENGAGED", xh, u, 321, 97.5, 12.0, 77, 1, y, 3.5, 9))
    st = proto.decode_state(m)
    assert st.state == "ENGAGED" and st.t_us == 5_000_000 and st.ticks == 321 and st.digest == 77
    assert st.fallbacks == 1 and st.ref_ahead_ms == 97.5 and st.gains_age_ms == 12.0
    assert st.gains_latency_ms == 3.5 and st.gains_seq == 9
    np.testing.assert_allclose(st.xh, xh, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st.u, u, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st.y, y, rtol=1e-6, atol=1e-6)
    other = _roundtrip(proto.ref_message(enc, 0, np.zeros((1, L.REF_DIM)), 1, 0))
    assert proto.decode_state(other) is None


def test_the_cpp_module_spells_the_protocols_offsets():
    """The hand-written glue and the Python protocol name one layout: a drift fails here."""
    text = CPP.read_text()
    consts = dict((k, int(v)) for k, v in re.findall(r"\b([A-Z][A-Z_0-9]*) = (\d+)", text))
    want = {"REF_N": proto.REF_N, "REF_DIGEST": proto.REF_DIGEST, "REF_S0": proto.REF_S0.start,
            "GAINS_FLAGS": proto.GAINS_FLAGS, "GAINS_DIGEST": proto.GAINS_DIGEST, "GAINS_G": proto.GAINS_G.start,
            "GAINS_TIMEOUT_MS": proto.GAINS_TIMEOUT_MS, "ST_XH": proto.ST_XH.start, "ST_U": proto.ST_U.start,
            "ST_TICKS": proto.ST_TICKS, "ST_REF_AHEAD_MS": proto.ST_REF_AHEAD_MS,
            "ST_GAINS_AGE_MS": proto.ST_GAINS_AGE_MS, "ST_DIGEST": proto.ST_DIGEST,
            "ST_FALLBACKS": proto.ST_FALLBACKS, "ST_Y": proto.ST_Y.start, "GAINS_STREAM": proto.GAINS_STREAM,
            "ST_GAINS_LATENCY_MS": proto.ST_GAINS_LATENCY_MS, "ST_GAINS_SEQ": proto.ST_GAINS_SEQ}
    assert {k: consts.get(k) for k in want} == want
    hpp = CPP.with_suffix(".hpp").read_text()
    states = re.search(r"enum class State : uint16_t \{ ([^}]*) \}", hpp).group(1)
    assert [s.split("=")[0].strip() for s in states.split(",")] == list(proto.STATES)
    for name in (proto.NAME_REF, proto.NAME_GAINS, proto.NAME_STOP, proto.NAME_STATE):
        assert f'"{name}"' in text


@pytest.mark.skipif(not compiler_available(), reason="no C++ compiler")
def test_digest_follows_the_loop_not_the_gains():
    a = onboard_build.sources(_art()).digest
    assert a == onboard_build.sources(_art(gains=np.asarray(DEFAULT_GAINS) * 1.1)).digest
    assert a != onboard_build.sources(_art(vehicle=X500)).digest
    assert a != onboard_build.sources(_art(dt=0.004)).digest
    assert 0 <= a < 2 ** 24 and float(np.float32(a)) == a
    with pytest.raises(ValueError, match="microseconds"):
        onboard_build.sources(_art(dt=0.0050005))


@pytest.mark.skipif(not compiler_available(), reason="no C++ compiler")
def test_cli_writes_the_module_tree_once(tmp_path):
    path = tmp_path / "artefact.pt"
    _art().save(str(path))
    out = tmp_path / "ext"
    cmd = [sys.executable, "-m", "px4_bridge.onboard_build", str(path), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    dig = onboard_build.sources(_art()).digest
    assert f"digest={dig}" in res.stderr
    mod = out / "src" / "metatune_onboard"
    names = sorted(p.name for p in mod.iterdir())
    assert names == sorted(["CMakeLists.txt", "MetatuneOnboard.cpp", "MetatuneOnboard.hpp", "metatune_step.h",
                            "metatune_step.cpp", "metatune_onboard_config.h"])
    assert (out / "src" / "CMakeLists.txt").read_text().count("metatune_onboard") == 1
    config = (mod / "metatune_onboard_config.h").read_text()
    assert "GENERATED" in config.splitlines()[0] and f"#define MT_DIGEST {dig}u" in config
    assert "#define MT_DT_US 5000u" in config and "#define MT_THRUST_NORM_N 20.0" in config
    before = {p.name: p.stat().st_mtime_ns for p in mod.iterdir()}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0 and "(0 files written)" in res.stderr
    assert {p.name: p.stat().st_mtime_ns for p in mod.iterdir()} == before
    bad = subprocess.run([sys.executable, "-m", "px4_bridge.onboard_build", str(tmp_path / "missing.pt"), "--out",
                          str(out)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "missing.pt" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.skipif(not compiler_available(), reason="no C++ compiler")
def test_digest_of_is_the_sources_digest_generated_once(monkeypatch):
    a = _art()
    want = onboard_build.sources(a).digest
    assert onboard_build.digest_of(a) == want
    calls = []
    real = onboard_build.sources
    monkeypatch.setattr(onboard_build, "sources", lambda *args, **kw: calls.append(1) or real(*args, **kw))
    assert onboard_build.digest_of(_art(gains=np.asarray(DEFAULT_GAINS) * 1.1)) == want and not calls
