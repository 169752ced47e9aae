"""Issue 14, findings 1 and 6 (artefacts): files are plain data read with weights_only=True,
a crafted pickle is refused without its payload ever running, every value is validated at
load with the caller's label and the field, and evaluate.py turns all of it into one line
and exit code 2."""
from __future__ import annotations

import os
import pickle
import subprocess
import sys

import pytest
import torch

from conftest import load_script
from metatune_torch.artefact import FORMAT, Artefact, check_plain, load_artefact
from metatune_torch.gains import DEFAULT_GAINS, GainBounds
from metatune_torch.policy import GainPolicy
from metatune_torch.vehicles import SIH_QUADX

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _gains_art(**kw):
    return Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS), **kw)


class Payload:
    """Unpickling this would run ``exec``: it writes the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('payload ran')",))


def _crafted(tmp_path, name="artefact.pt", as_zip=True):
    """A file that looks like an artefact but carries a payload (torch.save zip or a bare pickle)."""
    marker = tmp_path / f"{name}.PAYLOAD_RAN"
    good = _gains_art().to_dict()
    good["config"] = {"note": Payload(marker)}
    path = tmp_path / name
    if as_zip:
        torch.save(good, str(path))
    else:  # no tensors (plain pickle stores those as a torch global): the payload is the first thing met
        with open(path, "wb") as f:
            pickle.dump({"format": FORMAT, "config": good["config"]}, f, protocol=2)
    return path, marker


@pytest.mark.parametrize("as_zip", [True, False], ids=["torch_zip", "bare_pickle"])
def test_crafted_pickle_is_refused_and_its_payload_never_runs(tmp_path, as_zip):
    path, marker = _crafted(tmp_path, as_zip=as_zip)
    with pytest.raises(ValueError) as e:
        load_artefact(str(path), label="policy")
    msg = str(e.value)
    assert msg.startswith("policy: ") and str(path) in msg and "plain data" in msg and "\n" not in msg
    assert "exec" in msg  # names what it refused
    assert not marker.exists()
    # the payload is live: the unrestricted unpickler the old loader used runs it
    torch.load(str(path), weights_only=False) if as_zip else pickle.loads(path.read_bytes())
    assert marker.read_text() == "payload ran"


def test_crafted_artefact_through_evaluate_cli_is_one_line_and_exit_2(tmp_path):
    path, marker = _crafted(tmp_path)
    r = subprocess.run([sys.executable, "evaluate.py", f"policy={path}", f"hydra.run.dir={tmp_path / 'run'}",
                        "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert not marker.exists()
    assert "Traceback" not in r.stderr and r.stdout == ""
    errors = [line for line in r.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "policy: " in errors[0] and str(path) in errors[0]


def test_round_trip_is_plain_data_and_keeps_every_field(tmp_path):
    loop = {"motor_lag": True, "eso_saturation": True, "limits": {"tilt_max_deg": 45.0, "thrust_max_frac": 0.8},
            "rate_limit": 0.05}
    bounds = GainBounds.default()
    art = Artefact(mode="adj_adaptive", vehicle=SIH_QUADX, dt=0.005, period_steps=7,
                   gains=torch.tensor(DEFAULT_GAINS).repeat(3, 1), loop=loop, bounds=bounds, config={"seed": 3})
    p = tmp_path / "a.pt"
    art.save(str(p))
    raw = torch.load(str(p), weights_only=True)   # loads under the strictest unpickler
    assert raw["format"] == FORMAT == "metatune-artefact/2" and raw["loop"] == loop
    back = load_artefact(str(p))
    assert back.loop == loop and back.period_steps == 7 and back.gains.shape == (3, 18)
    assert back.vehicle == SIH_QUADX and back.config == {"seed": 3} and back.gain_bounds == bounds
    pol = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.01, policy=GainPolicy(hidden=8))
    pol.save(str(tmp_path / "p.pt"))
    pb = load_artefact(str(tmp_path / "p.pt"))
    x = torch.randn(2, pb.policy.net[0].in_features, dtype=torch.float64)
    assert pb.is_policy and pb.loop == {} and torch.allclose(pb.policy(x), pol.policy.double()(x))


def _tamper(tmp_path, fn, name="bad.pt"):
    d = _gains_art().to_dict()
    fn(d)
    p = tmp_path / name
    torch.save(d, str(p))
    return str(p)


@pytest.mark.parametrize("fn,field", [
    (lambda d: d["gains"].__setitem__((0, 6), float("nan")), "gains[kR_x] must be finite"),
    (lambda d: d["gains"].__setitem__((0, 0), float("inf")), "gains[kp_x] must be finite"),
    (lambda d: d["gains"].__setitem__((0, 9), -0.5), "gains[kW_x] must lie in"),
    (lambda d: d["gains"].__setitem__((0, 12), 1e6), "gains[eso_b1] must lie in"),
    (lambda d: d.__setitem__("dt", float("nan")), "dt must be a finite number > 0"),
    (lambda d: d.__setitem__("dt", 0.0), "dt must be a finite number > 0"),
    (lambda d: d.__setitem__("dt", -0.005), "dt must be a finite number > 0"),
    (lambda d: d.__setitem__("gains", torch.zeros(2, 17)), "gains must have shape"),
    (lambda d: d.__setitem__("period_steps", 0), "period_steps must be an integer in [1, 10000]"),
    (lambda d: d["vehicle"].__setitem__("mass", -1.0), "vehicle.mass"),
    (lambda d: d["vehicle"].__setitem__("wings", 2), "vehicle: unknown field"),
    (lambda d: d["eso"].__setitem__("delta_p", float("inf")), "eso.delta_p must be a finite number"),
    (lambda d: d["bounds"]["lo"].__setitem__(0, 50.0), "bounds: gain_bounds[kp_x]"),
    (lambda d: d.__setitem__("loop", {"tilt": float("nan")}), "loop.tilt must be finite"),
    (lambda d: d.__setitem__("loop", {"x": {1: 2}}), "loop.x: keys must be strings"),
    (lambda d: d.__setitem__("format", "metatune-artefact/1"), "format is 'metatune-artefact/1'"),
    (lambda d: d.__setitem__("format", "something-else"), "not a metatune-artefact/2 file"),
    (lambda d: d.__setitem__("extra", 1), "unknown field(s) ['extra']"),
    (lambda d: d.pop("loop"), "missing field(s) ['loop']"),
])
def test_every_value_is_validated_naming_label_file_and_field(tmp_path, fn, field):
    p = _tamper(tmp_path, fn)
    with pytest.raises(ValueError) as e:
        load_artefact(p, label="baseline")
    msg = str(e.value)
    assert msg.startswith("baseline: ") and p in msg and field in msg, msg


def test_policy_weights_are_checked(tmp_path):
    art = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.01, policy=GainPolicy(hidden=4))
    d = art.to_dict()
    d["policy"]["state_dict"]["net.0.weight"][0, 0] = float("nan")
    torch.save(d, str(tmp_path / "nan.pt"))
    with pytest.raises(ValueError, match=r"^policy: .*nan\.pt.*policy\.state_dict\['net\.0\.weight'\] holds non-finite"):
        load_artefact(str(tmp_path / "nan.pt"), label="policy")
    d = art.to_dict()
    d["policy"]["hidden"] = 0
    torch.save(d, str(tmp_path / "h0.pt"))
    with pytest.raises(ValueError, match=r"policy\.hidden must be an integer in \[1, 4096\], got 0"):
        load_artefact(str(tmp_path / "h0.pt"), label="policy")
    d = art.to_dict()
    d["policy"]["hidden"] = 5  # does not fit the stored weights
    torch.save(d, str(tmp_path / "h5.pt"))
    with pytest.raises(ValueError, match=r"policy\.state_dict\['net\.0\.weight'\] must be a float tensor of "
                                         r"shape \(5, 62\) for in_features=62, hidden=5, got float32 \(4, 62\)"):
        load_artefact(str(tmp_path / "h5.pt"), label="policy")


@pytest.mark.parametrize("content", [b"", b"\x80\x04garbage" * 7, os.urandom(512), b"PK\x03\x04" + b"0" * 64])
def test_truncated_empty_or_random_file_is_one_line_naming_it(tmp_path, content):
    good = tmp_path / "good.pt"
    _gains_art().save(str(good))
    p = tmp_path / "broken.pt"
    p.write_bytes(content or b"")
    with pytest.raises(ValueError) as e:
        load_artefact(str(p), label="policy")
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    data = good.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # a truncated real artefact
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_artefact(str(p), label="policy")


def test_saving_refuses_what_it_could_not_load(tmp_path):
    with pytest.raises(ValueError, match=r"gains\[kp_x\] must be finite"):
        Artefact(mode="x", vehicle=SIH_QUADX, dt=0.005, gains=torch.full((18,), float("nan"))).save(
            str(tmp_path / "n.pt"))
    with pytest.raises(ValueError, match=r"loop must be plain data|loop\.obj must be plain data"):
        _gains_art(loop={"obj": object()}).save(str(tmp_path / "o.pt"))
    assert not any(tmp_path.iterdir())
    check_plain({"a": [1, 2.5, "x", None, True, {"b": False}]}, "loop")  # plain: passes


def test_evaluate_refuses_bad_values_with_one_line(tmp_path):
    from hydra import compose, initialize_config_dir

    bad = _tamper(tmp_path, lambda d: d["gains"].__setitem__((0, 3), float("nan")), "nan_gains.pt")
    r = subprocess.run([sys.executable, "evaluate.py", f"baseline={bad}", f"hydra.run.dir={tmp_path / 'run'}",
                        "progress=false"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    errors = [line for line in r.stderr.splitlines() if "ERROR" in line]
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(errors) == 1, r.stderr[-1500:]
    assert all(n in errors[0] for n in ("baseline: ", "nan_gains.pt", "gains[kv_x] must be finite"))
    ev = load_script('evaluate.py')
    cases = [(["grid.speeds=[]"], "grid.speeds must not be empty"), (["grid.seeds=0"], "grid.seeds"),
             (["dt=nan"], "dt must be a finite number > 0"), (["threads=0"], "threads must be an integer >= 1"),
             ([f"policy_artefact={tmp_path / 'missing.pt'}"], "policy: no such artefact file"),
             (["backend=px4", "backend.setpoint_rate_hz=10"], "backend: offboard.setpoint_rate_hz must be >= 50")]
    for args, needle in cases:
        with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
            cfg = compose(config_name="evaluate", overrides=args)
        with pytest.raises(ValueError) as e:
            ev.prepare(cfg, str(tmp_path / "run"))
        assert needle in str(e.value) and "\n" not in str(e.value), (args, str(e.value))
