"""The generated C++ flown step (``metatune_torch.step_codegen``) reproduces the torch modules
it is generated from: ``ExtendedStateObserver.step`` (motor lag, rotor saturation),
``predicted_measurement``, ``GeometricController.step`` / ``.desired`` (limits: drag
feed-forward, thrust / tilt bounds, f >= 0, yaw clamp) to 1e-12 in float64 on random states
that drive every branch, and at float32 round-off in float32; ``OnlineController`` gives the
same commands with either engine; and the generated pair is plain C++ that builds on its own
(no torch, no heap, no intrinsics)."""
from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch import step_codegen as sc
from metatune_torch.allocation import mix_quad_x
from metatune_torch.artefact import Artefact
from metatune_torch.closed_loop import ClosedLoop, loop_settings
from metatune_torch.controller import ControllerLimits, GeometricController
from metatune_torch.disturbances import WindProfile
from metatune_torch.evaluation.plant import EvalPlant, PlantParams
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.observer import ESOShape, ExtendedStateObserver
from metatune_torch.online import OnlineController
from metatune_torch.policy import GainPolicy
from metatune_torch.so3 import exp_so3 as exp_t
from metatune_torch.tasks import make_tasks
from metatune_torch.vehicles import SIH_QUADX, X500

TOL = 1e-12
F32 = dict(rtol=2e-5, atol=2e-5)  # float32: a few ulp of values O(1-10), through ~100 rounded ops

pytestmark = pytest.mark.skipif(not sc.compiler_available(), reason="no C++ compiler")


def _rot(g, B, scale=1.0):
    return exp_t(torch.as_tensor(g.normal(0, scale, (B, 3))))


def _xh(g, B, big=False):
    xh = torch.zeros(B, L.XH_DIM, dtype=torch.float64)
    s = 3.0 if big else 0.3
    xh[:, L.XH_P] = torch.as_tensor(g.normal(0, 2, (B, 3)))
    xh[:, L.XH_V] = torch.as_tensor(g.normal(0, s * 3, (B, 3)))
    xh[:, L.XH_DF] = torch.as_tensor(g.normal(0, s * 5, (B, 3)))
    xh[:, L.XH_R] = _rot(g, B, 0.5 if big else 0.1).reshape(B, 9)
    xh[:, L.XH_W] = torch.as_tensor(g.normal(0, s * 4, (B, 3)))
    xh[:, L.XH_DT] = torch.as_tensor(g.normal(0, s * 0.2, (B, 3)))
    xh[:, L.XH_U] = torch.as_tensor(np.c_[g.uniform(0, 20, B), g.normal(0, 0.3, (B, 3))])
    return xh


def _u(g, B, big):
    s = 3.0 if big else 0.1
    return torch.as_tensor(np.c_[g.uniform(0, 30 if big else 12, B), g.normal(0, s, (B, 2)), g.normal(0, s / 4, B)])


def _step(obs, ctl, dtype=torch.float64):
    return sc.FlownStep.of(obs, ctl, dtype)


def _close(got, want, dtype):
    if dtype == torch.float64:
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=0, atol=TOL)
    else:  # float32 against the torch modules in float32, relative to the values' scale
        scale = max(1.0, float(want.abs().max()))
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=F32["rtol"], atol=F32["atol"] * scale)


def _ptr(t):
    import ctypes
    return ctypes.c_void_p(t.data_ptr())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("vehicle", [SIH_QUADX, X500])
@pytest.mark.parametrize("saturation", [True, False])
@pytest.mark.parametrize("motor_lag", [True, False])
def test_observer_step_and_prediction(vehicle, saturation, motor_lag, dtype):
    g = np.random.default_rng(1)
    obs = ExtendedStateObserver(vehicle, 0.005, ESOShape(), motor_lag=motor_lag, saturation=saturation)
    step = _step(obs, GeometricController(vehicle), dtype)
    B = 256
    for big in (False, True):
        xh, u = _xh(g, B, big), _u(g, B, big)
        # measurements near the prediction (linear zone) and far from it (fal's tails)
        y = obs.predicted_measurement(xh).clone()
        y[:, L.Y_P] += torch.as_tensor(g.normal(0, 0.5 if big else 0.01, (B, 3)))
        y[:, L.Y_R] = (L.mat(y[:, L.Y_R]) @ _rot(g, B, 0.5 if big else 0.01)).reshape(B, 9)
        psi = torch.as_tensor(g.uniform(1, 60, (B, 6)))
        xh, u, y, psi = (t.to(dtype) for t in (xh, u, y, psi))
        want = obs.step(xh, u, y, psi)
        _close(sc.observe(step, xh, u, y, psi), want, dtype)
        _close(sc.predict(step, xh), obs.predicted_measurement(xh), dtype)
        if dtype == torch.float64:  # the one-vehicle C entry points themselves
            sfx = "f64"
            for b in range(0, B, 8):
                one, y1 = torch.empty(L.XH_DIM, dtype=dtype), torch.empty(L.Y_DIM, dtype=dtype)
                args = [t[b].contiguous() for t in (xh, u, y, psi)]
                getattr(step.lib, f"mt_observe_{sfx}")(*map(_ptr, args), _ptr(one))
                np.testing.assert_allclose(one.numpy(), want[b].numpy(), rtol=0, atol=TOL)
                getattr(step.lib, f"mt_predict_{sfx}")(_ptr(args[0]), _ptr(y1))
                np.testing.assert_allclose(y1.numpy(), obs.predicted_measurement(xh[b:b + 1])[0].numpy(),
                                           rtol=0, atol=TOL)
    if saturation:  # the saturated branch really was taken
        sat = (mix_quad_x(u, obs.arm, obs.k_yaw, obs.t_max) @ obs._consts(u)[4].T - u).abs().max()
        assert float(sat) > 1.0


def test_rotation_exponential_and_mixer_branches():
    """Both sides of exp_so3's Taylor switch at θ² = 1e-2 (in the prediction, θ = dt |Ω̂|) and
    the mixer's pure-collective branch (its spread floor, in the saturated observer)."""
    g = np.random.default_rng(2)
    obs = ExtendedStateObserver(SIH_QUADX, 0.005, ESOShape(), saturation=True)
    step = _step(obs, GeometricController(SIH_QUADX))
    B = 200
    for scale in (1e-4, 0.05, 0.3, 2.0):  # θ = dt |Ω̂|
        xh = _xh(g, B)
        xh[:, L.XH_W] = torch.as_tensor(g.normal(0, scale, (B, 3))) / obs.dt
        np.testing.assert_allclose(sc.predict(step, xh).numpy(), obs.predicted_measurement(xh).numpy(),
                                   rtol=0, atol=TOL)
    xh, cmd = _xh(g, 500), _u(g, 500, True)
    cmd[:10, 1:] = 0.0  # pure collective (spread floor)
    y, psi = obs.predicted_measurement(xh), torch.as_tensor(g.uniform(1, 60, (500, 6)))
    np.testing.assert_allclose(sc.observe(step, xh, cmd, y, psi).numpy(), obs.step(xh, cmd, y, psi).numpy(),
                               rtol=0, atol=TOL)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("limits", [ControllerLimits(), ControllerLimits(drag_ff=False, tilt_max_deg=30.0,
                                                                         yaw_torque_max=0.02), None])
def test_controller_step_and_desired_attitude(limits, dtype):
    g = np.random.default_rng(3)
    ctl = GeometricController(SIH_QUADX, limits)
    step = _step(ExtendedStateObserver(SIH_QUADX, 0.005), ctl, dtype)
    B = 256
    for big in (False, True):
        xh = _xh(g, B, big)
        r = torch.zeros(B, L.REF_DIM, dtype=torch.float64)
        r[:, L.R_P] = torch.as_tensor(g.normal(0, 2, (B, 3)))
        r[:, L.R_V] = torch.as_tensor(g.normal(0, 3, (B, 3)))
        r[:, L.R_A] = torch.as_tensor(g.normal(0, 8 if big else 1, (B, 3)))
        r[:, L.R_YAW] = torch.as_tensor(g.uniform(-3, 3, (B, 1)))
        r[:, L.R_W.start:L.R_DW.stop] = torch.as_tensor(g.normal(0, 1, (B, 6)))
        theta = torch.as_tensor(np.asarray(DEFAULT_GAINS[:12]) * g.uniform(0.5, 2, (B, 12)))
        xh, r, theta = (t.to(dtype) for t in (xh, r, theta))
        u, Rd = sc.control(step, xh, r, theta)
        _close(u, ctl.step(xh, r, theta), dtype)
        _close(Rd, ctl.desired(xh, r, theta), dtype)
        if dtype == torch.float64:  # the one-vehicle C entry point
            for b in range(0, B, 8):
                u1, Rd1 = torch.empty(4, dtype=dtype), torch.empty(9, dtype=dtype)
                step.lib.mt_control_f64(*(_ptr(t[b].contiguous()) for t in (xh, r, theta)), _ptr(u1), _ptr(Rd1))
                np.testing.assert_allclose(u1.numpy(), u[b].numpy(), rtol=0, atol=TOL)
                np.testing.assert_allclose(Rd1.numpy().reshape(3, 3), Rd[b].numpy(), rtol=0, atol=TOL)
    if limits is not None:  # the bounds were hit: yaw clamped, some f = 0
        assert np.isclose(float(u[:, 3].abs().max()), limits.yaw_torque_max) and bool((u[:, 0] == 0).any())


def _artefacts():
    settings = loop_settings(ClosedLoop.default(SIH_QUADX, 0.005))
    torch.manual_seed(0)
    return [Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS), loop=settings),
            Artefact(mode="metatune", vehicle=SIH_QUADX, dt=0.005, policy=GainPolicy().double(),
                     loop=dict(settings, rate_limit=0.05))]


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("which", [0, 1], ids=["fixed", "policy"])
def test_online_controller_engines_fly_the_same(which, batch):
    """Circles at 2-4 m/s on the evaluation plant, every 7th tick coasted (y=None): both
    engines give the same commands, estimates, gains and desired attitude along the flight."""
    art = _artefacts()[which]
    n = 400
    tasks = make_tasks(["circle_2d"] * batch, [4.0, 3.0, 2.0][:batch], [WindProfile()] * batch, n, dt=0.005)
    runs = {}
    for engine in ("torch", "cpp"):
        ctl = OnlineController(art, batch, engine=engine)
        assert ctl.engine == engine
        plant = EvalPlant(SIH_QUADX, PlantParams(physics_dt=0.005, latency=0.0), batch)
        plant.reset(tasks.x0[:, :L.X_BODY_DIM])
        zero_n, zero_d = torch.zeros(batch, 9, dtype=torch.float64), torch.zeros(batch, 6, dtype=torch.float64)
        us, xhs = [], []
        for k in range(n):
            y = None if (k % 7 == 6) else plant.measure(zero_n)
            u = ctl.step(y, tasks.ref[:, k], tasks.task_features[:, k])
            plant.step(u, zero_d, 0.005)
            us.append(u.clone())
            xhs.append(ctl.xh.clone())
            if engine == "cpp" and k % 50 == 0:  # the R_d it kept is the controller's
                want = ctl.controller.desired(ctl.xh, tasks.ref[:, k], ctl.gains[:, L.G_THETA])
                np.testing.assert_allclose(ctl.desired, want.numpy(), rtol=0, atol=TOL)
        runs[engine] = torch.stack(us), torch.stack(xhs), ctl.gains.clone()
    (u_t, x_t, g_t), (u_c, x_c, g_c) = runs["torch"], runs["cpp"]
    assert float((u_t - u_c).abs().max()) < 1e-10 and float((x_t - x_c).abs().max()) < 1e-10
    assert float((g_t - g_c).abs().max()) < 1e-10
    assert float(u_t[:, :, 0].std()) > 0.1  # it flew


def test_auto_engine_falls_back_to_torch_where_cpp_does_not_apply():
    art = _artefacts()[0]
    assert OnlineController(art, 1).engine == "cpp"
    assert OnlineController(art, 1, dtype=torch.float32).engine == "torch"
    with pytest.raises(ValueError, match="engine"):
        OnlineController(art, 1, dtype=torch.float32, engine="cpp")
    with pytest.raises(ValueError, match="engine must be one of"):
        OnlineController(art, 1, engine="numpy")


class _Atan2Controller(GeometricController):
    """A user controller with a libm function the AVX-512 sweep has no form for."""

    def step(self, xh, r, theta):
        u = super().step(xh, r, theta)
        return torch.cat((u[:, :1], u[:, 1:] + 1e-3 * torch.atan2(xh[:, L.XH_W], xh[:, L.XH_V])), -1)


class _CumsumController(GeometricController):
    """A user controller with an op along the features that no scalar form spells."""

    def step(self, xh, r, theta):
        return torch.cumsum(super().step(xh, r, theta), dim=-1)


def test_a_user_module_is_generated_or_refused_with_a_clear_error():
    g = np.random.default_rng(4)
    obs = ExtendedStateObserver(SIH_QUADX, 0.005)
    xh, theta = _xh(g, 64), torch.as_tensor(np.asarray(DEFAULT_GAINS[:12]) * g.uniform(0.5, 2, (64, 12)))
    r = torch.zeros(64, L.REF_DIM, dtype=torch.float64)
    ctl = _Atan2Controller(SIH_QUADX)
    u, _ = sc.control(_step(obs, ctl), xh, r, theta)
    np.testing.assert_allclose(u.numpy(), ctl.step(xh, r, theta).numpy(), rtol=0, atol=TOL)
    with pytest.raises(sc.StepCodegenError, match="cannot be written as scalar C"):
        sc.step_sources(obs, _CumsumController(SIH_QUADX))


def _strip_comments(src):
    return re.sub(r"//[^\n]*|/\*.*?\*/", "", src, flags=re.S)


def test_generated_pair_is_plain_cpp_that_builds_alone(tmp_path):
    """The .h/.cpp pair: marked generated, no heap, no intrinsics, no torch; it passes
    ``g++ -fsyntax-only`` and links with a C main that flies one tick in both precisions,
    giving torch's command."""
    obs, ctl = ExtendedStateObserver(SIH_QUADX, 0.005, saturation=True), GeometricController(SIH_QUADX)
    h, cpp = sc.write_step_sources(tmp_path / "gen", obs, ctl)
    header, source = open(h).read(), open(cpp).read()
    for text in (header, source):
        assert "GENERATED by metatune_torch.step_codegen" in text.splitlines()[0]
        code = _strip_comments(text)
        for bad in (r"\bnew\b", r"\bmalloc\b", r"\bcalloc\b", r"\bstd::vector\b", r"_mm\d*_", r"__m\d+",
                    r"immintrin", r"torch", r"\bATen\b", r"\bthrow\b"):
            assert not re.search(bad, code), bad
    assert 'extern "C"' in source and "mt_step_f64" in header and "mt_step_f32" in header
    cxx = sc.compiler()
    flags = ["-std=c++17", "-O2", "-ffp-contract=off"]
    strict = ["-Wall", "-Wextra", "-Wshadow", "-Wfloat-equal", "-Wdouble-promotion", "-Wpedantic", "-Wconversion",
              "-Werror"]  # as a flight-controller build (PX4's) is strict
    res = subprocess.run([cxx, *flags, *strict, "-fsyntax-only", cpp], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]

    # one tick of a hover-ish state through mt_step, from C (no C++ in the caller)
    g = np.random.default_rng(5)
    xh = _xh(g, 1)
    y = obs.predicted_measurement(xh) + 0.01
    u0, r = _u(g, 1, False), torch.zeros(1, L.REF_DIM, dtype=torch.float64)
    r[:, L.R_V] = 1.0
    gains = torch.tensor(DEFAULT_GAINS, dtype=torch.float64)[None]
    def arr(name, t):
        return f"static const T {name}[] = {{{', '.join(repr(float(v)) for v in t.reshape(-1))}}};"

    main = tmp_path / "gen" / "main.c"
    main.write_text("\n".join([
        '#include <stdio.h>', '#include "metatune_step.h"',
        "#define T double", arr("xh", xh), arr("y", y), arr("u0", u0), arr("r", r), arr("g", gains), "#undef T",
        "int main(void) {",
        "  double xo[MT_XH_DIM], u[MT_U_DIM], Rd[9]; float xf[MT_XH_DIM], yf[MT_Y_DIM], u0f[4], rf[MT_REF_DIM], "
        "gf[MT_GAIN_DIM], xof[MT_XH_DIM], uf[4];",
        "  int i, s = mt_step_f64(xh, u0, y, g + MT_PSI_OFFSET, r, g + MT_THETA_OFFSET, MT_OBSERVE | MT_CONTROL, "
        "xo, u, Rd, NULL);",
        "  for (i = 0; i < MT_XH_DIM; ++i) xf[i] = (float)xh[i];",
        "  for (i = 0; i < MT_Y_DIM; ++i) yf[i] = (float)y[i];",
        "  for (i = 0; i < 4; ++i) u0f[i] = (float)u0[i];",
        "  for (i = 0; i < MT_REF_DIM; ++i) rf[i] = (float)r[i];",
        "  for (i = 0; i < MT_GAIN_DIM; ++i) gf[i] = (float)g[i];",
        "  s += mt_step_f32(xf, u0f, yf, gf + MT_PSI_OFFSET, rf, gf + MT_THETA_OFFSET, MT_OBSERVE | MT_CONTROL, "
        "xof, uf, NULL, NULL);",
        '  for (i = 0; i < 4; ++i) printf("%.17g %.9g\\n", u[i], (double)uf[i]);',
        "  return s;", "}", ""]))
    cc = shutil.which("gcc") or shutil.which("cc")
    obj_main = tmp_path / "main.o"
    if cc is not None:
        res = subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-O2", "-c", str(main), "-o", str(obj_main)],
                             capture_output=True, text=True)
    else:
        res = subprocess.run([cxx, "-x", "c", "-std=c99", "-O2", "-c", str(main), "-o", str(obj_main)],
                             capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    exe = tmp_path / "tick"
    res = subprocess.run([cxx, *flags, cpp, str(obj_main), "-o", str(exe)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    res = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stdout + res.stderr
    got = np.array([[float(v) for v in ln.split()] for ln in res.stdout.split("\n") if ln.strip()])
    xh1 = obs.step(xh, u0, y, gains[:, L.G_PSI])
    want = ctl.step(xh1, r, gains[:, L.G_THETA])[0].numpy()
    np.testing.assert_allclose(got[:, 0], want, rtol=0, atol=TOL)
    np.testing.assert_allclose(got[:, 1], want, rtol=F32["rtol"], atol=F32["atol"] * max(1.0, np.abs(want).max()))


def test_a_built_step_loads_from_the_cache_without_tracing(tmp_path, monkeypatch):
    """The package's own modules are keyed by their configuration: a second process (here: an
    empty in-process table) loads the cached library without generating the source; the
    source is still there when asked for, and a changed configuration is built anew."""
    monkeypatch.setenv("METATUNE_KERNEL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(sc, "_BUILT", {})
    obs, ctl = ExtendedStateObserver(SIH_QUADX, 0.005, saturation=True), GeometricController(SIH_QUADX)
    first = sc.FlownStep.of(obs, ctl)
    assert any(p.name.startswith("step_") and p.suffix == ".so" for p in (tmp_path / "cache").iterdir())
    monkeypatch.setattr(sc, "_BUILT", {})
    real = sc.step_sources
    monkeypatch.setattr(sc, "step_sources", lambda *a, **k: pytest.fail("traced again"))
    again = sc.FlownStep.of(ExtendedStateObserver(SIH_QUADX, 0.005, saturation=True), GeometricController(SIH_QUADX))
    g = np.random.default_rng(6)
    xh, r = _xh(g, 8), torch.zeros(8, L.REF_DIM, dtype=torch.float64)
    theta = torch.as_tensor(np.asarray(DEFAULT_GAINS[:12]) * g.uniform(0.5, 2, (8, 12)))
    np.testing.assert_allclose(sc.control(again, xh, r, theta)[0].numpy(), ctl.step(xh, r, theta).numpy(),
                               rtol=0, atol=TOL)
    monkeypatch.setattr(sc, "step_sources", real)
    assert again.source == first.source and again.header == first.header
    with pytest.raises(AssertionError):  # another limit: another library (it must trace)
        monkeypatch.setattr(sc, "step_sources", lambda *a, **k: (_ for _ in ()).throw(AssertionError("traced")))
        sc.FlownStep.of(obs, GeometricController(SIH_QUADX, ControllerLimits(tilt_max_deg=40.0)))


@pytest.mark.parametrize("vehicle", [SIH_QUADX, X500])
def test_initial_estimate_is_the_online_controllers(vehicle):
    """``mt_initial`` (the estimate an onboard flight starts from) = ``OnlineController.initial_estimate``
    at the reference sample's velocity and acceleration, to 1e-12 in float64."""
    import ctypes

    obs, ctl = ExtendedStateObserver(vehicle, 0.005, saturation=True), GeometricController(vehicle)
    step = _step(obs, ctl)
    fn = step.lib.mt_initial_f64
    fn.argtypes, fn.restype = [ctypes.c_void_p] * 3, None
    g = np.random.default_rng(11)
    art = Artefact(mode="adj_fixed", vehicle=vehicle, dt=0.005, gains=torch.tensor(DEFAULT_GAINS))
    online = OnlineController(art, engine="torch")
    for trial in range(8):
        y = torch.zeros(1, L.Y_DIM, dtype=torch.float64)
        y[:, L.Y_P] = torch.as_tensor(g.normal(0, 3, (1, 3)))
        y[:, L.Y_R] = _rot(g, 1, 0.6).reshape(1, 9)
        y[:, L.Y_W] = torch.as_tensor(g.normal(0, 1, (1, 3)))
        r = torch.as_tensor(g.normal(0, 2, (1, L.REF_DIM)))
        r[:, L.R_A] *= 3.0 if trial % 2 else 0.1  # up to beyond 1 g
        xh = torch.full((1, L.XH_DIM), float("nan"), dtype=torch.float64)
        fn(_ptr(y), _ptr(r), _ptr(xh))
        want = online.initial_estimate(y, r[:, L.R_V], r[:, L.R_A])
        np.testing.assert_allclose(xh.numpy(), want.numpy(), rtol=0, atol=TOL)


_ARM_CXX = next((c for c in ("arm-none-eabi-g++", "arm-linux-gnueabihf-g++") if shutil.which(c)), None)


@pytest.mark.skipif(_ARM_CXX is None, reason="no ARM cross compiler (apt-get install g++-arm-linux-gnueabihf)")
def test_float32_step_builds_for_a_flight_controller(tmp_path):
    """The float32 pair (``write_step_sources(dtype=float32)``, what a single-precision FPU wants)
    builds for a Cortex-M7 (PX4's FMUv5+ class) with flight-controller warnings as errors, holds
    no static data, and calls nothing but libm's float functions (no double emulation, no heap)."""
    obs, ctl = ExtendedStateObserver(SIH_QUADX, 0.005, saturation=True), GeometricController(SIH_QUADX)
    _, cpp = sc.write_step_sources(tmp_path / "gen", obs, ctl, dtype=torch.float32)
    obj = tmp_path / "step_m7.o"
    res = subprocess.run([_ARM_CXX, "-std=c++17", "-O2", "-ffp-contract=off", "-mcpu=cortex-m7", "-mthumb",
                          "-mfpu=fpv5-sp-d16", "-mfloat-abi=hard", "-fno-exceptions", "-fno-rtti", "-Wall", "-Wextra",
                          "-Wshadow", "-Wdouble-promotion", "-Wconversion", "-Werror", "-c", cpp, "-o", str(obj)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    nm = _ARM_CXX.replace("g++", "nm")
    undefined = set(subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split())
    undefined.discard("U")
    assert undefined <= {"sqrtf", "sinf", "cosf", "sincosf", "powf", "expf", "logf", "atan2f", "tanhf"}, undefined
    size = subprocess.run([_ARM_CXX.replace("g++", "size"), str(obj)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in size.stdout.splitlines()[1].split()[:3])
    assert data == 0 and bss == 0 and text < 64_000, size.stdout
