"""Eager vs compiled engine: per-step times, loss + gradient end to end, compile time apart.

Runs, at ``B`` tasks × ``N`` steps (default 64 × 2000, float32, 1 thread):

1. compile time of the compiled engine's two graphs (forward step, adjoint step) at ``B``
   and at the big batch, cold (a fresh inductor cache directory) and warm (a second
   process on that cache), each in its own subprocess;
2. per-step times of one closed-loop step and one adjoint step: eager, compiled through
   ``engine.step`` / ``engine.step_vjp``, and per step inside the sweeps
   ``engine.steps`` / ``engine.steps_vjp`` (what rollouts and the adjoint call);
3. forward rollout alone and loss + gradient w.r.t. the gains, end to end: plain autograd
   through the eager rollout, the adjoint on the eager engine and on the compiled one,
   with the gradient's error against the eager adjoint;
4. task-steps per second at a big batch (default 1024) for both engines;
5. a ``torch.profiler`` table of the compiled loss + gradient (each compiled step is one
   C++ call; ``TORCHINDUCTOR_CPP_ENABLE_KERNEL_PROFILE=1`` adds its kernels).

Times are medians over ``--repeats`` runs: wall clock and, in brackets, this process's
CPU time (the steadier number on a shared machine).
"""
from __future__ import annotations

import argparse
import json
import os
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

from _common import clock as timed  # noqa: E402
from metatune_torch import layout as L  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp  # noqa: E402
from metatune_torch.engines import make_engine  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.rollout import autograd_loss, rollout  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402


def fmt(wall, cpu, per=1, unit="s"):
    k = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
    return f"{wall / per * k:9.3f} {unit} ({cpu / per * k:.3f})"


def tasks(B, N, dtype):
    tb = TaskDistribution(duration=N * 0.005).sample(B, seed=0, dtype=dtype)
    assert tb.ref.shape[1] == N, tb.ref.shape
    return tb.inputs()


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
    """Compile (or load from the cache) the two graphs, forward step and adjoint step, at
    each batch size the benchmark uses, through the public entry points; print the seconds."""
    loop = ClosedLoop.default()
    out = {}
    for B in (ARGS.batch, ARGS.big_batch):
        if B <= 0:
            continue
        x0, xh0, ref, dist, noise = tasks(B, 20, dtype)
        gains = default_gains(B, 1, dtype)
        t0 = time.perf_counter()
        rollout(loop, gains, x0, xh0, ref, dist, noise, path="compiled")
        t1 = time.perf_counter()
        g = gains.clone().requires_grad_()
        adjoint_loss(loop, g, x0, xh0, ref, dist, noise, path="compiled")[0].sum().backward()
        t2 = time.perf_counter()
        out[f"forward@B={B}"], out[f"adjoint@B={B}"] = t1 - t0, t2 - t1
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
    for label, (times, wall) in compile_times().items():
        parts = "  ".join(f"{k} {v:.1f} s" for k, v in times.items())
        print(f"{label:5s}: {parts}   (process wall {wall:.1f} s incl. imports)")

    loop = ClosedLoop.default()
    comp = make_engine(loop, "compiled")
    fa, ba = step_args(loop, B, dtype)
    x0, xh0, ref, dist, noise = tasks(B, N, dtype)
    gains0 = default_gains(B, 1, dtype)
    G = gains0[:, [0] * N]

    print(f"\n## one step, B={B}: wall per step (cpu)")
    with torch.no_grad():
        reps = max(20, 200 // max(1, B // 64))
        for name, fn in (("eager step", lambda: closed_loop_step(loop, *fa)),
                         ("eager step_vjp", lambda: closed_loop_step_vjp(loop, *ba)),
                         ("compiled step", lambda: comp.step(*fa)),
                         ("compiled step_vjp", lambda: comp.step_vjp(*ba))):
            fn()
            w, c, _ = timed(lambda: [fn() for _ in range(reps)], R)
            print(f"{name:30s} {fmt(w, c, reps, 'us')}")
        u, ell, xn, yn, xhn = comp.steps(x0, xh0, ref, dist, noise[:, 1:], G)
        X, XH = torch.cat((x0[:, None], xn), 1), torch.cat((xh0[:, None], xhn), 1)
        vjp_args = (X[:, :N], XH[:, :N], u, yn, X[:, 1:], ref, dist, noise[:, 1:], G, x0.new_full((B,), 1.0 / N),
                    x0.new_zeros(B, L.X_DIM), x0.new_zeros(B, L.XH_DIM))
        w, c, _ = timed(lambda: comp.steps(x0, xh0, ref, dist, noise[:, 1:], G), R)
        print(f"{'compiled steps (per step)':30s} {fmt(w, c, N, 'us')}")
        w, c, _ = timed(lambda: comp.steps_vjp(*vjp_args), R)
        print(f"{'compiled steps_vjp (per step)':30s} {fmt(w, c, N, 'us')}")

    print(f"\n## forward rollout alone, B={B} N={N}: wall (cpu)")
    for path in ("eager", "compiled"):
        w, c, _ = timed(lambda: rollout(loop, gains0, x0, xh0, ref, dist, noise, path=path),
                        1 if path == "eager" else R)
        print(f"{path:30s} {fmt(w, c)}")

    print(f"\n## loss + gradient w.r.t. the gains, B={B} N={N}: wall (cpu), rel. error vs eager adjoint")

    def grad_of(path):
        def run():
            g = gains0.clone().requires_grad_()
            if path == "autograd":
                loss = autograd_loss(loop, g, x0, xh0, ref, dist, noise)
            else:
                loss = adjoint_loss(loop, g, x0, xh0, ref, dist, noise, path=path)[0]
            return torch.autograd.grad(loss.sum(), g)[0]
        return run

    paths = [] if ARGS.no_autograd else [("plain autograd (eager)", grad_of("autograd"), 1)]
    paths += [("adjoint, eager", grad_of("eager"), 1), ("adjoint, compiled", grad_of("compiled"), R)]
    results, ref_grad = {}, None
    for name, fn, reps in paths:
        w, c, g = timed(fn, reps)
        results[name] = w
        if name == "adjoint, eager":
            ref_grad = g
        err = "" if ref_grad is None else f"   rel.err {((g - ref_grad).abs().max() / ref_grad.abs().max()).item():.1e}"
        print(f"{name:30s} {fmt(w, c)}{err}")
    base = results.get("plain autograd (eager)")
    if base:
        print("speed-up vs plain autograd: " + "  ".join(f"{k}: {base / v:.1f}x" for k, v in results.items()))

    if ARGS.big_batch > 0:
        Bb, Nb = ARGS.big_batch, 200
        xb = tasks(Bb, Nb, dtype)
        gb = default_gains(Bb, 1, dtype)
        print(f"\n## throughput, B={Bb} (N={Nb}): task-steps/s (wall)")
        for path in ("eager", "compiled"):
            def grad():
                g = gb.clone().requires_grad_()
                adjoint_loss(loop, g, *xb, path=path)[0].sum().backward()
            grad()
            wf, _, _ = timed(lambda: rollout(loop, gb, *xb, path=path), R)
            wg, _, _ = timed(grad, R)
            print(f"{path:10s} forward {Bb * Nb / wf:12.3e}   loss + gradient {Bb * Nb / wg:12.3e}")

    print("\n## profile: adjoint, compiled, one loss + gradient (top ops by self CPU)")
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        grad_of("compiled")()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=60))


if __name__ == "__main__":
    main()
