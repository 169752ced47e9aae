"""Gradient time and memory of the adjoint, per step engine, vs plain autograd, as N grows.

For each horizon N (B tasks, float32, CPU) it measures, side by side in one run and for
each step engine (``--paths``, default ``eager compiled``; see ``metatune_torch.engines``):
the forward rollout alone and loss + gradient with the adjoint Function; and once, loss +
gradient with plain autograd backprop through the eager rollout (the reference) — for
fixed gains (J = 1) and time-varying gains (J = N/10, a new gain vector every 50 ms).
It also records the memory each method keeps for its backward pass (saved tensors, see
``_common.SavedTensorBytes``) and each path's relative gradient error against autograd.

Compile time is measured apart, before any timing: the first forward and the first
loss + gradient of the compiled path on a fresh inductor cache (``--cache-dir`` to reuse
one), minus a second, steady call, in wall seconds. The compiled engine compiles one
graph per step function and batch size, which serves every N, so later calls do not
compile. Then task-steps per second at a big batch
(``--big-batch``, default 1024, N = 200) for every path.

Times are this process's CPU seconds, wall seconds in brackets: on a shared VM the
hypervisor steals CPU time at varying rates (40 % was seen here), which CPU time leaves
out, so the ratios use it. It prints Markdown tables and ends with one line::

    slope_N=<log-log slope of the best path's adjoint time vs N> adaptive_over_fixed=<its
    time ratio at N=2000> speedup_vs_autograd=<autograd time / best path's time at N=2000>
    speedup_wall=<the same in wall time> best_path=<name> forward_s=<its forward time at N=2000> compile_s=<cold compile, s>
    mem_ratio_vs_autograd=<adjoint / autograd saved bytes at N=2000>
    max_rel_err_vs_autograd=<x> task_steps_per_s_B1024=<best path, loss + gradient>

``--quick`` runs N in {250, 500, 1000} with B = 16 (ratios then refer to the largest N).
"""
from __future__ import annotations

import argparse
import os
import tempfile


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N in {250, 500, 1000}, B = 16")
    ap.add_argument("--batch", type=int, default=None, help="tasks per batch (default 64, quick 16)")
    ap.add_argument("--horizons", type=int, nargs="+", default=None, help="horizons N to run")
    ap.add_argument("--paths", nargs="+", default=["eager", "compiled"], help="step engines to time")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--repeats", type=int, default=5,
                    help="interleaved rounds over all horizons for the non-eager paths, median taken "
                         "(eager and autograd run once per horizon: tens of seconds each)")
    ap.add_argument("--big-batch", type=int, default=1024, help="B of the throughput table (0 skips it)")
    ap.add_argument("--skip-autograd-above", type=int, default=100000,
                    help="skip plain autograd for N above this (memory)")
    ap.add_argument("--skip-eager-above", type=int, default=100000,
                    help="skip the eager adjoint and forward for N above this (time)")
    ap.add_argument("--cache-dir", default=None,
                    help="inductor cache dir (default: a fresh temporary one, so the compile time is cold)")
    return ap.parse_args(argv)


ARGS = parse() if __name__ == "__main__" else None
if ARGS is not None:  # before torch is imported, so the compile time is a cold one
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = ARGS.cache_dir or tempfile.mkdtemp(prefix="metatune_inductor_")

import logging  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402

import torch  # noqa: E402

from _common import SavedTensorBytes, clock, setup  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.rollout import autograd_loss, rollout  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402

log = logging.getLogger("adjoint_scaling")
NAN = float("nan")


def grad_run(method, loop, gains0, inputs, keep):
    """Gradient of the mean loss over the tasks ``keep`` (the healthy ones: a diverged
    task's adjoint gradient is zero by design, autograd's is not, so they are compared
    on the tasks that flew). ``method``: ``autograd`` or an engine path for the adjoint."""
    gains = gains0.clone().requires_grad_()
    with SavedTensorBytes() as mem:
        if method == "autograd":
            loss = autograd_loss(loop, gains, *inputs)
        else:
            loss = adjoint_loss(loop, gains, *inputs, path=method)[0]
    (g,) = torch.autograd.grad(torch.where(keep, loss, torch.zeros_like(loss)).mean(), gains)
    return g, mem.nbytes


def fit_slope(ns, ts):
    x = [math.log(n) for n in ns]
    y = [math.log(t) for t in ts]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y)) / sum((a - mx) ** 2 for a in x)


def compile_time(loop, path, B, n):
    """Seconds the first forward and the first loss + gradient spend compiling (first call
    minus a steady second call), at ``B`` tasks and ``n`` steps."""
    tb = TaskDistribution(duration=n * 0.005).sample(B, seed=1, dtype=torch.float32)
    gains0 = default_gains(B, 1, torch.float32)
    keep = torch.ones(B, dtype=torch.bool)
    out = {}
    for what, fn in (("forward", lambda: rollout(loop, gains0, *tb.inputs(), path=path)),
                     ("backward", lambda: grad_run(path, loop, gains0, tb.inputs(), keep))):
        first, _, _ = clock(fn)  # wall: compiling runs gcc in child processes
        steady, _, _ = clock(fn)
        out[what] = first - steady
    return out


def throughput(loop, paths, B, n=200):
    """Task-steps per second of the forward rollout and of loss + gradient at batch ``B``."""
    tb = TaskDistribution(duration=n * 0.005).sample(B, seed=2, dtype=torch.float32)
    gains0 = default_gains(B, 1, torch.float32)
    keep = torch.ones(B, dtype=torch.bool)
    rows = {}
    for path in paths:
        grad_run(path, loop, gains0, tb.inputs(), keep)  # warm-up (a new batch size compiles once)
        t_fwd = min(clock(lambda: rollout(loop, gains0, *tb.inputs(), path=path))[1] for _ in range(2))
        t_grad = min(clock(lambda: grad_run(path, loop, gains0, tb.inputs(), keep))[1] for _ in range(2))
        rows[path] = (B * n / t_fwd, B * n / t_grad)
    return rows


def main(args):
    setup(args.threads)
    B = args.batch or (16 if args.quick else 64)
    ns = args.horizons or ([250, 500, 1000] if args.quick else [250, 500, 1000, 2000, 4000])
    ref_n = 2000 if 2000 in ns else max(ns)
    paths = list(args.paths)
    loop = ClosedLoop.default()
    log.info("B = %d tasks, float32, CPU, %d thread(s), paths %s; times in CPU seconds (wall in brackets)\n",
             B, args.threads, paths)

    compiled = {p: compile_time(loop, p, B, min(ns)) for p in paths if p != "eager"}
    for p, c in compiled.items():
        log.info("compile time, path %s (cold cache %s): forward graph %.1f s, adjoint graph %.1f s, total %.1f s",
                 p, os.environ.get("TORCHINDUCTOR_CACHE_DIR"), c["forward"], c["backward"], sum(c.values()))

    full = TaskDistribution(duration=max(ns) * 0.005).sample(B, seed=0, dtype=torch.float32)
    cells = [(n, label, J) for n in ns for label, J in (("fixed", 1), ("time-varying", max(1, n // 10)))]

    def cell_inputs(n, J):
        return default_gains(B, J, torch.float32), (full.x0, full.xh0, full.ref[:, :n], full.dist[:, :n],
                                                    full.noise[:, :n + 1])

    # the slow references, once per cell: eager adjoint and plain autograd (tens of seconds each)
    res, crashed, fast = {}, 0, [p for p in paths if p != "eager"]
    for n, label, J in cells:
        gains0, inputs = cell_inputs(n, J)
        ro = rollout(loop, gains0, *inputs)
        keep = ~ro.crashed
        crashed += int(ro.crashed.sum())
        r = res[(n, label)] = {"keep": keep}
        if "eager" in paths:
            if n > args.skip_eager_above:
                r["eager"] = dict(fwd=[NAN], adj=[NAN], fwd_wall=[NAN], adj_wall=[NAN], mem=NAN, g=None)
            else:
                w_fwd, t_fwd, _ = clock(lambda: rollout(loop, gains0, *inputs, path="eager"))
                w_adj, t_adj, (g, m) = clock(lambda: grad_run("eager", loop, gains0, inputs, keep))
                r["eager"] = dict(fwd=[t_fwd], adj=[t_adj], fwd_wall=[w_fwd], adj_wall=[w_adj], mem=m, g=g)
        if n <= args.skip_autograd_above:
            w_ag, t_ag, (g_ag, m_ag) = clock(lambda: grad_run("autograd", loop, gains0, inputs, keep))
        else:
            t_ag, w_ag, g_ag, m_ag = NAN, NAN, None, NAN
        r["autograd"] = dict(adj=t_ag, adj_wall=w_ag, mem=m_ag, g=g_ag)
        log.info("N=%d %s: %sautograd %.3f s", n, label,
                 f"eager forward {r['eager']['fwd'][0]:.3f} s adjoint {r['eager']['adj'][0]:.3f} s, "
                 if "eager" in paths else "", t_ag)

    # the fast paths: --repeats rounds over all cells, interleaved, so that a slow or fast
    # spell of the machine spreads over every N instead of bending the slope; medians taken
    for p in fast:
        for n, label, J in cells:
            res[(n, label)][p] = dict(fwd=[], adj=[], fwd_wall=[], adj_wall=[])
    for _ in range(args.repeats):
        for p in fast:
            for n, label, J in cells:
                gains0, inputs = cell_inputs(n, J)
                r = res[(n, label)][p]
                w_fwd, t_fwd, _ = clock(lambda: rollout(loop, gains0, *inputs, path=p))
                w_adj, t_adj, (g, m) = clock(lambda: grad_run(p, loop, gains0, inputs, res[(n, label)]["keep"]))
                r["fwd"].append(t_fwd), r["fwd_wall"].append(w_fwd), r["adj"].append(t_adj), r["adj_wall"].append(w_adj)
                r["mem"], r["g"] = m, g
    for (n, label), r in res.items():
        g_ag = r["autograd"].pop("g")
        for p in paths:
            q = r[p]
            for k in ("fwd", "adj", "fwd_wall", "adj_wall"):
                q[k] = statistics.median(q[k])
            g = q.pop("g")
            q["err"] = NAN if g is None or g_ag is None else ((g - g_ag).abs().max() / g_ag.abs().max()).item()
        log.info("N=%d %s: %s", n, label,
                 ", ".join(f"{p} forward {r[p]['fwd']:.3f} s adjoint {r[p]['adj']:.3f} s" for p in fast))

    head = " | ".join(f"{p} forward | {p} adjoint" for p in paths)
    log.info("\n## loss + gradient and forward-only time, B = %d: CPU seconds (wall seconds)\n", B)
    log.info("| N | gains | J | %s | autograd | %s |", head, " | ".join(f"speed-up {p}" for p in paths))
    log.info("|---|---|---|%s", "---|" * (3 * len(paths) + 1))
    for n, label, J in cells:
        r = res[(n, label)]
        cells = " | ".join(f"{r[p]['fwd']:.3f} ({r[p]['fwd_wall']:.3f}) | {r[p]['adj']:.3f} ({r[p]['adj_wall']:.3f})"
                           for p in paths)
        ups = " | ".join(f"{r['autograd']['adj'] / r[p]['adj']:.2f}" for p in paths)
        log.info("| %d | %s | %d | %s | %.3f (%.3f) | %s |", n, label, J, cells, r["autograd"]["adj"],
                 r["autograd"]["adj_wall"], ups)
    log.info("\n## memory kept for the backward pass [MiB] and relative gradient error vs autograd\n")
    log.info("| N | gains | %s | autograd | mem ratio | %s |", " | ".join(f"{p} mem" for p in paths),
             " | ".join(f"{p} rel. err" for p in paths))
    log.info("|---|---|%s", "---|" * (2 * len(paths) + 2))
    for (n, label), r in res.items():
        p0 = paths[0]
        log.info("| %d | %s | %s | %.1f | %.3f | %s |", n, label,
                 " | ".join(f"{r[p]['mem'] / 2**20:.1f}" for p in paths), r["autograd"]["mem"] / 2**20,
                 r[p0]["mem"] / r["autograd"]["mem"], " | ".join(f"{r[p]['err']:.1e}" for p in paths))

    tp = throughput(loop, paths, args.big_batch) if args.big_batch > 0 else {}
    if tp:
        log.info("\n## throughput at B = %d (N = 200): task-steps per CPU second\n", args.big_batch)
        log.info("| path | forward | loss + gradient |\n|---|---|---|")
        for p, (f, g) in tp.items():
            log.info("| %s | %.3e | %.3e |", p, f, g)

    at_ref = res[(ref_n, "fixed")]
    best = min(paths, key=lambda p: at_ref[p]["adj"] if not math.isnan(at_ref[p]["adj"]) else math.inf)
    slope = fit_slope(ns, [res[(n, "fixed")][best]["adj"] for n in ns])
    ad_over_fixed = res[(ref_n, "time-varying")][best]["adj"] / at_ref[best]["adj"]
    errs = [r[p]["err"] for r in res.values() for p in paths if not math.isnan(r[p]["err"])]
    log.info("\nratios at N = %d, best path %s; %d task rollouts diverged (left out of the gradient comparison)",
             ref_n, best, crashed)
    print(f"slope_N={slope:.3f} adaptive_over_fixed={ad_over_fixed:.3f} "
          f"speedup_vs_autograd={at_ref['autograd']['adj'] / at_ref[best]['adj']:.3f} "
          f"speedup_wall={at_ref['autograd']['adj_wall'] / at_ref[best]['adj_wall']:.3f} best_path={best} "
          f"forward_s={at_ref[best]['fwd']:.3f} compile_s={sum(compiled.get(best, {}).values()):.1f} "
          f"mem_ratio_vs_autograd={at_ref[best]['mem'] / at_ref['autograd']['mem']:.4f} "
          f"max_rel_err_vs_autograd={max(errs) if errs else NAN:.2e} "
          f"task_steps_per_s_B{args.big_batch}={tp[best][1] if best in tp else NAN:.3e}")


if __name__ == "__main__":
    main(ARGS)
