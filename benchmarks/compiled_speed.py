"""Eager vs compiled engine: per-step times, loss + gradient end to end, compile time apart.

Runs, at ``B`` tasks × ``N`` steps (default 64 × 2000, float32, 1 thread):

1. compile time of the compiled graphs, cold (a fresh inductor cache directory) and warm
   (a second process on that cache), each in its own subprocess;
2. per-step times of one closed-loop step and one adjoint step: eager, the compiled
   single-step graphs (``engine.step`` / ``engine.step_vjp``, what today's per-step
   loops in ``rollout.py`` / ``adjoint.py`` call), and the compiled sweeps
   (``engine.steps`` / ``engine.steps_vjp``: all ``N`` steps in one call);
3. forward rollout alone and loss + gradient w.r.t. the gains, end to end: plain autograd
   through the eager rollout, the adjoint on the eager engine, the adjoint on the compiled
   engine's single steps (``adjoint_loss(..., path="compiled")`` as it is), and the
   adjoint on the compiled sweeps (:func:`sweep_adjoint`, the orchestration ``adjoint.py``
   would use with ``steps``/``steps_vjp``), with the gradient's error against the eager
   adjoint;
4. task-steps per second at a big batch (default 1024) on the sweeps;
5. a ``torch.profiler`` table of the fastest loss + gradient path. (The compiled sweep is
   a single C++ call; ``TORCHINDUCTOR_CPP_ENABLE_KERNEL_PROFILE=1`` adds its kernels.)

Times are medians over ``--repeats`` runs: wall clock and, in brackets, this process's
CPU time (the steadier number on a shared machine).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--batch", type=int, default=64, help="tasks B (default 64)")
    ap.add_argument("--steps", type=int, default=2000, help="control steps N (default 2000)")
    ap.add_argument("--big-batch", type=int, default=1024, help="B for the throughput line (default 1024, 0 skips)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per timing (median, default 3)")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--no-autograd", action="store_true", help="skip plain autograd (the slowest line)")
    ap.add_argument("--cache-dir", default=None,
                    help="inductor cache dir (default: a fresh temporary one, so the first compile is cold)")
    ap.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


ARGS = parse()
if ARGS.cache_dir is None:
    ARGS.cache_dir = tempfile.mkdtemp(prefix="metatune_inductor_")
os.environ["TORCHINDUCTOR_CACHE_DIR"] = ARGS.cache_dir  # before torch is imported

import torch  # noqa: E402

from metatune_torch import layout as L  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp  # noqa: E402
from metatune_torch.engines import make_engine  # noqa: E402
from metatune_torch.gain_sources import schedule_index  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.rollout import autograd_loss, rollout  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402


def timed(fn, repeats):
    """Median wall and CPU seconds of ``fn()`` and its last result."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), out


def fmt(wall, cpu, per=1, unit="s"):
    k = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
    return f"{wall / per * k:9.3f} {unit} ({cpu / per * k:.3f})"


def tasks(B, N, dtype):
    tb = TaskDistribution(duration=N * 0.005).sample(B, seed=0, dtype=dtype)
    assert tb.ref.shape[1] == N, tb.ref.shape
    return tb.inputs()


def sweep_adjoint(engine, loop, gains, x0, xh0, ref, dist, noise):
    """Per-task loss (B,) and ∂(Σ_b L_b)/∂Θ (B,J,18) with one ``steps`` and one ``steps_vjp``
    call: the orchestration of ``adjoint._AdjointRollout`` (less its crash handling) on the
    compiled sweeps."""
    B, N = ref.shape[:2]
    J = gains.shape[1]
    jidx = schedule_index(N, J)
    G = gains[:, jidx]
    with torch.no_grad():
        u, ell, x_next, y_next, xh_next = engine.steps(x0, xh0, ref, dist, noise[:, 1:], G)
        X = torch.cat((x0[:, None], x_next), 1)
        XH = torch.cat((xh0[:, None], xh_next), 1)
        w = x0.new_full((B,), 1.0 / N)
        _, _, g_theta, _, _, _ = engine.steps_vjp(X[:, :N], XH[:, :N], u, y_next, X[:, 1:], ref, dist, noise[:, 1:],
                                                  G, w, x0.new_zeros(B, L.X_DIM), x0.new_zeros(B, L.XH_DIM))
        g_gains = x0.new_zeros(B, J, L.GAIN_DIM).index_add_(1, jidx, g_theta)
    return ell.mean(1), g_gains


def sweep_forward(engine, gains, x0, xh0, ref, dist, noise):
    N = ref.shape[1]
    G = gains[:, schedule_index(N, gains.shape[1])]
    with torch.no_grad():
        return engine.steps(x0, xh0, ref, dist, noise[:, 1:], G)


def step_args(loop, B, dtype):
    """Arguments of one closed-loop step and one adjoint step from a short rollout."""
    x0, xh0, ref, dist, noise = tasks(B, 20, dtype)
    gains = default_gains(B, 1, dtype)
    ro = rollout(loop, gains, x0, xh0, ref, dist, noise)
    k = 10
    fwd = (ro.x[:, k], ro.xh[:, k], ref[:, k], dist[:, k], noise[:, k + 1], gains[:, 0])
    g = torch.Generator().manual_seed(0)
    bwd = (ro.x[:, k], ro.xh[:, k], ro.u[:, k], ro.y[:, k + 1], ro.x[:, k + 1], ref[:, k], dist[:, k],
           noise[:, k + 1], gains[:, 0], x0.new_full((B,), 1.0 / 20),
           torch.randn(B, L.X_DIM, generator=g).to(dtype), torch.randn(B, L.XH_DIM, generator=g).to(dtype))
    return tuple(t.contiguous() for t in fwd), tuple(t.contiguous() for t in bwd)


def compile_only(dtype):
    """Compile (or load from the cache) every graph the benchmark uses; print the seconds."""
    loop = ClosedLoop.default()
    engine = make_engine(loop, "compiled")
    out = {}
    for B in (ARGS.batch, ARGS.big_batch):
        if B <= 0:
            continue
        fa, ba = step_args(loop, B, dtype)
        inputs = tasks(B, 20, dtype)
        gains = default_gains(B, 1, dtype)
        with torch.no_grad():
            G = gains[:, [0] * 20]
            for name, fn in (("steps", lambda: engine.steps(*inputs[:2], inputs[2], inputs[3], inputs[4][:, 1:], G)),
                             ("steps_vjp", lambda: sweep_adjoint(engine, loop, gains, *inputs)),
                             ("step", lambda: engine.step(*fa)), ("step_vjp", lambda: engine.step_vjp(*ba))):
                if B != ARGS.batch and name.startswith("step") and not name.startswith("steps"):
                    continue  # the single-step graphs only run at the main batch
                t0 = time.perf_counter()
                fn()
                out[f"{name}@B={B}"] = time.perf_counter() - t0
    print("COMPILE " + json.dumps(out))


def compile_times():
    cmd = [sys.executable, os.path.abspath(__file__), "--compile-only", "--cache-dir", ARGS.cache_dir,
           "--threads", str(ARGS.threads), "--batch", str(ARGS.batch), "--big-batch", str(ARGS.big_batch),
           "--dtype", ARGS.dtype]
    res = {}
    for label in ("cold", "warm"):
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        line = [x for x in p.stdout.splitlines() if x.startswith("COMPILE ")]
        if p.returncode or not line:
            print(p.stdout[-3000:], p.stderr[-3000:])
            raise SystemExit(f"compile subprocess failed ({label})")
        res[label] = (json.loads(line[0][8:]), wall)
    return res


def main():
    torch.set_num_threads(ARGS.threads)
    dtype = getattr(torch, ARGS.dtype)
    if ARGS.compile_only:
        compile_only(dtype)
        return
    B, N, R = ARGS.batch, ARGS.steps, ARGS.repeats
    print(f"# compiled_speed: B={B} N={N} {ARGS.dtype} threads={ARGS.threads} repeats={R} "
          f"torch {torch.__version__} load avg {os.getloadavg()[0]:.1f}")

    print("\n## compile time (separate processes; cache dir %s)" % ARGS.cache_dir)
    ct = compile_times()
    for label, (times, wall) in ct.items():
        parts = "  ".join(f"{k} {v:.1f} s" for k, v in times.items())
        print(f"{label:5s}: {parts}   (process wall {wall:.1f} s incl. imports)")

    loop = ClosedLoop.default()
    eager, comp = make_engine(loop, "eager"), make_engine(loop, "compiled")
    fa, ba = step_args(loop, B, dtype)

    print(f"\n## one step, B={B}: wall per step (cpu)")
    with torch.no_grad():
        reps = max(20, 200 // max(1, B // 64))
        rows = [("eager step", lambda: closed_loop_step(loop, *fa)),
                ("eager step_vjp", lambda: closed_loop_step_vjp(loop, *ba)),
                ("compiled step", lambda: comp.step(*fa)),
                ("compiled step_vjp", lambda: comp.step_vjp(*ba))]
        per_step = {}
        for name, fn in rows:
            fn()
            w, c, _ = timed(lambda: [fn() for _ in range(reps)], R)
            per_step[name] = w / reps
            print(f"{name:24s} {fmt(w, c, reps, 'us')}")

    x0, xh0, ref, dist, noise = tasks(B, N, dtype)
    gains0 = default_gains(B, 1, dtype)
    for name, fn in (("compiled steps (per step)", lambda: sweep_forward(comp, gains0, x0, xh0, ref, dist, noise)),):
        fn()
        w, c, _ = timed(fn, R)
        print(f"{name:24s} {fmt(w, c, N, 'us')}")
    with torch.no_grad():
        G = gains0[:, [0] * N]
        u, ell, xn, yn, xhn = comp.steps(x0, xh0, ref, dist, noise[:, 1:], G)
        X, XH = torch.cat((x0[:, None], xn), 1), torch.cat((xh0[:, None], xhn), 1)
        vjp_args = (X[:, :N], XH[:, :N], u, yn, X[:, 1:], ref, dist, noise[:, 1:], G, x0.new_full((B,), 1.0 / N),
                    x0.new_zeros(B, L.X_DIM), x0.new_zeros(B, L.XH_DIM))
        comp.steps_vjp(*vjp_args)
        w, c, _ = timed(lambda: comp.steps_vjp(*vjp_args), R)
        print(f"{'compiled steps_vjp (per step)':24s} {fmt(w, c, N, 'us')}")

    print(f"\n## forward rollout alone, B={B} N={N}: wall (cpu)")
    fwd_rows = [("eager rollout", lambda: rollout(loop, gains0, x0, xh0, ref, dist, noise, path="eager")),
                ("compiled step loop", lambda: rollout(loop, gains0, x0, xh0, ref, dist, noise, path="compiled")),
                ("compiled sweep", lambda: sweep_forward(comp, gains0, x0, xh0, ref, dist, noise))]
    for name, fn in fwd_rows:
        w, c, _ = timed(fn, 1 if name.startswith("eager") else R)
        print(f"{name:24s} {fmt(w, c)}")

    print(f"\n## loss + gradient w.r.t. the gains, B={B} N={N}: wall (cpu), rel. error vs eager adjoint")

    def grad_of(path):
        def run():
            g = gains0.clone().requires_grad_()
            if path == "autograd":
                loss = autograd_loss(loop, g, x0, xh0, ref, dist, noise)
            else:
                loss = adjoint_loss(loop, g, x0, xh0, ref, dist, noise, path=path)[0]
            return loss.detach(), torch.autograd.grad(loss.sum(), g)[0]
        return run

    paths = [("plain autograd (eager)", grad_of("autograd"), 1)] if not ARGS.no_autograd else []
    paths += [("adjoint, eager", grad_of("eager"), 1),
              ("adjoint, compiled step", grad_of("compiled"), R),
              ("adjoint, compiled sweep", lambda: sweep_adjoint(comp, loop, gains0, x0, xh0, ref, dist, noise), R)]
    results, ref_grad = {}, None
    for name, fn, reps in paths:
        fn()  # warm-up (and a finished compile)
        w, c, (loss, g) = timed(fn, reps)
        results[name] = w
        if name == "adjoint, eager":
            ref_grad = g
        err = "" if ref_grad is None else f"   rel.err {((g - ref_grad).abs().max() / ref_grad.abs().max()).item():.1e}"
        print(f"{name:24s} {fmt(w, c)}{err}")
    base = results.get("plain autograd (eager)")
    best = min(results, key=results.get)
    if base:
        print("speed-up vs plain autograd: " + "  ".join(f"{k}: {base / v:.1f}x" for k, v in results.items()))

    if ARGS.big_batch > 0:
        Bb, Nb = ARGS.big_batch, 200
        xb = tasks(Bb, Nb, dtype)
        gb = default_gains(Bb, 1, dtype)
        sweep_forward(comp, gb, *xb)
        sweep_adjoint(comp, loop, gb, *xb)
        wf, cf, _ = timed(lambda: sweep_forward(comp, gb, *xb), R)
        wg, cg, _ = timed(lambda: sweep_adjoint(comp, loop, gb, *xb), R)
        fab, bab = step_args(loop, Bb, dtype)
        with torch.no_grad():
            we, _, _ = timed(lambda: [closed_loop_step(loop, *fab) for _ in range(10)], R)
            wev, _, _ = timed(lambda: [closed_loop_step_vjp(loop, *bab) for _ in range(10)], R)
        print(f"\n## throughput, B={Bb} (N={Nb}): task-steps/s (wall)")
        print(f"compiled sweep forward      {Bb * Nb / wf:12.3e}   eager step {Bb * 10 / we:12.3e}")
        print(f"compiled sweep loss + grad  {Bb * Nb / wg:12.3e}   eager step + step_vjp "
              f"{Bb * 10 / (we + wev):12.3e}")

    print(f"\n## profile: {best}, one loss + gradient (top ops by self CPU)")
    fn = dict((n, f) for n, f, _ in paths)[best]
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=60))


if __name__ == "__main__":
    main()
