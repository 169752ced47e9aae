"""Gradient time and memory of the adjoint vs plain autograd, as the horizon grows.

For each horizon N (B tasks, float32, CPU) it measures, side by side in one run:
the forward rollout alone, loss + gradient with the adjoint Function, and loss +
gradient with plain autograd backprop through the same rollout — for fixed gains
(J = 1) and time-varying gains (J = N/10, a new gain vector every 50 ms) — plus the
memory each method keeps for its backward pass (saved tensors, see
``_common.SavedTensorBytes``) and the adjoint's relative gradient error against autograd.
It prints a Markdown table and ends with one line::

    slope_N=<log-log slope of adjoint time vs N> adaptive_over_fixed=<time ratio at N=2000>
    speedup_vs_autograd=<autograd time / adjoint time at N=2000>
    mem_ratio_vs_autograd=<adjoint / autograd saved bytes at N=2000> max_rel_err_vs_autograd=<x>

(all on one line). ``--quick`` runs N in {250, 500, 1000} with B = 16 (ratios then
refer to the largest N run).
"""
from __future__ import annotations

import argparse
import logging
import math

import torch

from _common import SavedTensorBytes, setup, timed
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.gains import default_gains
from metatune_torch.rollout import autograd_loss, rollout
from metatune_torch.tasks import TaskDistribution

log = logging.getLogger("adjoint_scaling")


def grad_run(method, loop, gains0, inputs, keep):
    """Gradient of the mean loss over the tasks ``keep`` (the healthy ones: a diverged
    task's adjoint gradient is zero by design, autograd's is not, so they are compared
    on the tasks that flew)."""
    gains = gains0.clone().requires_grad_()
    with SavedTensorBytes() as mem:
        if method == "adjoint":
            loss = adjoint_loss(loop, gains, *inputs)[0]
        else:
            loss = autograd_loss(loop, gains, *inputs)
    (g,) = torch.autograd.grad(torch.where(keep, loss, torch.zeros_like(loss)).mean(), gains)
    return g, mem.nbytes


def fit_slope(ns, ts):
    x = [math.log(n) for n in ns]
    y = [math.log(t) for t in ts]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y)) / sum((a - mx) ** 2 for a in x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="N in {250, 500, 1000}, B = 16 (under a minute)")
    ap.add_argument("--batch", type=int, default=None, help="tasks per batch (default 64, quick 16)")
    ap.add_argument("--horizons", type=int, nargs="+", default=None, help="horizons N to run")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--skip-autograd-above", type=int, default=100000,
                    help="skip plain autograd for N above this (memory)")
    args = ap.parse_args(argv)
    setup(args.threads)
    B = args.batch or (16 if args.quick else 64)
    ns = args.horizons or ([250, 500, 1000] if args.quick else [250, 500, 1000, 2000, 4000])
    ref_n = 2000 if 2000 in ns else max(ns)
    loop = ClosedLoop.default()
    dist = TaskDistribution(duration=max(ns) * 0.005)
    full = dist.sample(B, seed=0, dtype=torch.float32)
    rows, res, crashed = [], {}, 0
    log.info("B = %d tasks, float32, CPU, %d thread(s); gradient = loss + gradient wall time (s)\n", B, args.threads)
    for n in ns:
        inputs = (full.x0, full.xh0, full.ref[:, :n], full.dist[:, :n], full.noise[:, :n + 1])
        for label, J in (("fixed", 1), ("time-varying", max(1, n // 10))):
            gains0 = default_gains(B, J, torch.float32)
            t_fwd, ro = timed(lambda: rollout(loop, gains0, *inputs))
            keep = ~ro.crashed
            crashed += int(ro.crashed.sum())
            t_adj, (g_adj, m_adj) = timed(lambda: grad_run("adjoint", loop, gains0, inputs, keep))
            if n <= args.skip_autograd_above:
                t_ag, (g_ag, m_ag) = timed(lambda: grad_run("autograd", loop, gains0, inputs, keep))
                err = ((g_adj - g_ag).abs().max() / g_ag.abs().max()).item()
            else:
                t_ag = m_ag = err = float("nan")
            res[(n, label)] = dict(fwd=t_fwd, adj=t_adj, ag=t_ag, m_adj=m_adj, m_ag=m_ag, err=err)
            rows.append(f"| {n} | {label} | {J} | {t_fwd:.3f} | {t_adj:.3f} | {t_ag:.3f} | {t_ag / t_adj:.2f} | "
                        f"{m_adj / 2**20:.1f} | {m_ag / 2**20:.1f} | {m_adj / m_ag:.3f} | {err:.1e} |")
            log.info("N=%d %s: forward %.3f s, adjoint %.3f s, autograd %.3f s", n, label, t_fwd, t_adj, t_ag)
    log.info("\n| N | gains | J | forward [s] | adjoint grad [s] | autograd grad [s] | speed-up | "
             "adjoint mem [MiB] | autograd mem [MiB] | mem ratio | rel. err |")
    log.info("|---|---|---|---|---|---|---|---|---|---|---|")
    log.info("\n".join(rows))
    slope = fit_slope(ns, [res[(n, "fixed")]["adj"] for n in ns])
    r = res[(ref_n, "fixed")]
    ad_over_fixed = res[(ref_n, "time-varying")]["adj"] / r["adj"]
    max_err = max(v["err"] for v in res.values() if not math.isnan(v["err"]))
    log.info("\nratios at N = %d; %d task rollouts diverged (left out of the gradient comparison)", ref_n, crashed)
    print(f"slope_N={slope:.3f} adaptive_over_fixed={ad_over_fixed:.3f} speedup_vs_autograd={r['ag'] / r['adj']:.3f} "
          f"mem_ratio_vs_autograd={r['m_adj'] / r['m_ag']:.4f} max_rel_err_vs_autograd={max_err:.2e}")


if __name__ == "__main__":
    main()
