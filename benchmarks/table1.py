"""Table I of the paper: direct gain tuning with forward-sensitivity vs adjoint gradients.

Six methods tune gains directly (no policy), each from the same initial gains, on the same
tasks, for the same number of Adam iterations:

    dt_base              forward sensitivity, controller gains only, observer loss terms zero
    dt_fixed             forward sensitivity, all 18 gains, fixed in time
    dt_adaptive_history  forward sensitivity, time-varying gains, one pass (reset per interval)
    dt_adaptive_ctg      forward sensitivity, time-varying gains, one pass per interval (exact)
    adj_fixed            adjoint (``adjoint_loss``), J = 1
    adj_adaptive         adjoint, J = duration × update rate intervals (20 Hz by default)

(see ``metatune_torch/sensitivity.py`` for exactly what each forward variant computes).
Each task gets its own gains (B independent tuning problems solved as one batch); the
objective is Σ_b L_b, the per-task loss of the closed loop (for dt_base: its DiffTune loss).
Adam runs on log-gains η = log Θ (so gains stay positive) and, after every step, η is
clamped to the log of ``GainBounds.default()`` (so gains stay in their safety box).
The initial gains are ``default_gains`` multiplied by exp(perturb·z), z ~ N(0,1) per gain
(one draw, shared by every task and method): a detuned start with room to improve.

The timed part of an iteration is loss + gradient dL/dΘ from the gains (forward rollout
included, the Adam update and log-chain rule excluded); the methods run round-robin
within each iteration so that load drift on a shared machine hits all alike. Reported:
final position RMSE (m, mean over tasks, ``Rollout.position_rmse``, after the last
update; crashed tasks counted separately), median wall and CPU time of the gradient per
iteration, and the wall time relative to adj_fixed. Writes ``table1.md``,
``curves.csv`` and ``rmse_curves.png`` (RMSE and loss per iteration) into ``--out``.
Status goes to stdout through ``logging``; the last line printed is::

    adj_fixed_over_dt_fixed=<time ratio> ctg_over_adj_adaptive=<time ratio> rmse_adj_adaptive=<m>
    rmse_adj_fixed=<m> rmse_dt_base=<m> rmse_dt_history=<m>

(on one line). ``--quick``: 2 tasks, 0.2 s flights, 4 intervals, 4 iterations (< 1 min; a smoke run). The default run
(4 tasks, 1 s flights, J = 10, 12 iterations) takes about 8 minutes on a shared 2-core CPU.
"""
from __future__ import annotations

import argparse
import csv
import logging
import os
import statistics
import sys
import time

import torch
from tqdm import tqdm

from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.gains import GAIN_NAMES, GainBounds, default_gains
from metatune_torch.rollout import rollout
from metatune_torch.sensitivity import difftune_loop, forward_sensitivity
from metatune_torch.tasks import TaskDistribution

log = logging.getLogger("table1")

METHODS = ("dt_base", "dt_fixed", "dt_adaptive_history", "dt_adaptive_ctg", "adj_fixed", "adj_adaptive")
LABELS = {"dt_base": "DT-Base", "dt_fixed": "DT-Fixed", "dt_adaptive_history": "DT-Adaptive (History)",
          "dt_adaptive_ctg": "DT-Adaptive (CTG)", "adj_fixed": "Adj-Fixed", "adj_adaptive": "Adj-Adaptive"}
ADAPTIVE = ("dt_adaptive_history", "dt_adaptive_ctg", "adj_adaptive")


def gradient(method, loop, gains, inputs):
    """Per-task loss (B,), dL/dΘ (B,J,18) and the rollout, for one method at gains Θ."""
    if method.startswith("adj"):
        g = gains.clone().requires_grad_()
        loss, ro = adjoint_loss(loop, g, *inputs)
        (grad,) = torch.autograd.grad(loss.sum(), g)
        return loss.detach(), grad, ro
    res = forward_sensitivity(loop, gains, *inputs, variant=method)
    return res.loss, res.grad, res.rollout


def initial_gains(perturb: float, seed: int, bounds: GainBounds) -> torch.Tensor:
    """``default_gains`` × exp(perturb·z), clamped into the bounds; shape (18,)."""
    z = torch.randn(len(GAIN_NAMES), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    g = default_gains(1, 1)[0, 0] * torch.exp(perturb * z)
    lo, hi = bounds.tensors(g)
    return torch.minimum(torch.maximum(g, lo), hi)


def mean_rmse(ro, ref):
    """(mean RMSE over the tasks that did not crash (m), number crashed)."""
    r = ro.position_rmse(ref)
    ok = ~torch.isnan(r)
    return (float(r[ok].mean()) if bool(ok.any()) else float("nan")), int((~ok).sum())


def run(args):
    dt = 0.005
    dist = TaskDistribution(duration=args.duration, dt=dt)
    tasks = dist.sample(args.tasks, seed=args.seed)
    inputs = tasks.inputs()
    N = tasks.n_steps
    J = max(1, min(N, int(round(args.duration * args.update_hz))))
    loop = ClosedLoop.default(dt=dt)
    base_loop = difftune_loop(loop)  # dt_base's own loss; evaluated on the full loss too
    bounds = GainBounds.default()
    g0 = initial_gains(args.perturb, args.seed, bounds)
    log.info("tasks: %d (%s), %.2f s flights (N = %d steps of %.0f ms), wind up to %.1f N + gusts, sensor noise on",
             tasks.batch, ", ".join(f"{k}@{float(v):.1f}m/s" for k, v in zip(tasks.kinds, tasks.speeds)),
             args.duration, N, dt * 1e3, dist.force)
    log.info("time-varying methods: J = %d gain intervals (%.0f Hz); %d Adam iterations, lr %.3g on log-gains, "
             "clamped to GainBounds.default(); initial gains = defaults × exp(%.2f z)",
             J, args.update_hz, args.iters, args.lr, args.perturb)

    lo, hi = (t.log() for t in bounds.tensors(g0))
    state = {}
    for m in METHODS:
        Jm = J if m in ADAPTIVE else 1
        eta = g0.log().expand(tasks.batch, Jm, len(GAIN_NAMES)).clone().requires_grad_()
        state[m] = {"eta": eta, "opt": torch.optim.Adam([eta], lr=args.lr), "wall": [], "cpu": [],
                    "rmse": [], "loss": [], "crashed": []}

    for it in tqdm(range(args.iters), desc="iterations", file=sys.stderr, disable=args.no_progress):
        for m in METHODS:
            s = state[m]
            gains = s["eta"].detach().exp()
            t0, c0 = time.perf_counter(), time.process_time()
            loss, grad, ro = gradient(m, loop, gains, inputs)
            s["wall"].append(time.perf_counter() - t0)
            s["cpu"].append(time.process_time() - c0)
            r, nc = mean_rmse(ro, tasks.ref)
            s["rmse"].append(r), s["loss"].append(float(loss.nanmean())), s["crashed"].append(nc)
            # dL/dη = Θ ∘ dL/dΘ; crashed tasks already carry zero gradient
            s["opt"].zero_grad()
            s["eta"].grad = (gains * grad).nan_to_num(0.0)
            s["opt"].step()
            with torch.no_grad():
                s["eta"].copy_(torch.maximum(torch.minimum(s["eta"], hi), lo))
        log.debug("iteration %d: %s", it, " ".join(f"{m}={state[m]['rmse'][-1]:.4f}" for m in METHODS))

    results = {}
    for m in METHODS:
        s = state[m]
        gains = s["eta"].detach().exp()
        ro = rollout(loop, gains, *inputs)
        r, nc = mean_rmse(ro, tasks.ref)
        s["rmse"].append(r), s["crashed"].append(nc)
        s["loss"].append(float(rollout(base_loop if m == "dt_base" else loop, gains, *inputs).loss.nanmean()))
        results[m] = {"rmse": r, "crashed": nc, "wall": statistics.median(s["wall"]),
                      "cpu": statistics.median(s["cpu"]), "J": gains.shape[1], "rmse0": s["rmse"][0]}
    return tasks, J, state, results


def table(results, n_tasks):
    ref = results["adj_fixed"]["wall"]
    lines = ["| Method | gains | J | initial RMSE (m) | final RMSE (m) | crashed | grad time (ms, median wall) | "
             "CPU (ms, median) | time / Adj-Fixed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in METHODS:
        r = results[m]
        which = "θ (12)" if m == "dt_base" else "θ, ψ (18)"
        lines.append(f"| {LABELS[m]} | {which} | {r['J']} | {r['rmse0']:.4f} | {r['rmse']:.4f} | "
                     f"{r['crashed']}/{n_tasks} | {r['wall'] * 1e3:.0f} | {r['cpu'] * 1e3:.0f} | "
                     f"{r['wall'] / ref:.2f} |")
    return "\n".join(lines)


def write_outputs(out, state, md):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "table1.md"), "w") as f:
        f.write(md + "\n")
    with open(os.path.join(out, "curves.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration"] + [f"rmse_{m}" for m in METHODS] + [f"loss_{m}" for m in METHODS])
        for i in range(len(state[METHODS[0]]["rmse"])):
            w.writerow([i] + [state[m]["rmse"][i] for m in METHODS] + [state[m]["loss"][i] for m in METHODS])
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for m in METHODS:
        it = range(len(state[m]["rmse"]))
        # the exact forward variants retrace the adjoint's curves: dashed on top keeps both visible
        style = {"linestyle": "--", "linewidth": 1.2} if m.startswith("dt") else {"linewidth": 3.0, "alpha": 0.6}
        axes[0].plot(it, state[m]["rmse"], label=LABELS[m], marker=".", **style)
        axes[1].plot(it, state[m]["loss"], label=LABELS[m], marker=".", **style)
    axes[0].set(xlabel="Adam iteration", ylabel="position RMSE (m), mean over tasks", title="RMSE over training")
    axes[1].set(xlabel="Adam iteration", ylabel="loss (each method's own objective)", yscale="log",
                title="Loss over training (DT-Base: no observer terms)")
    for ax in axes:
        ax.xaxis.get_major_locator().set_params(integer=True)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(out, "rmse_curves.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 2 tasks, 0.2 s, 20 Hz (J = 4), 4 iterations (under a minute)")
    ap.add_argument("--tasks", type=int, default=None, help="tasks B (default 4; quick 2)")
    ap.add_argument("--duration", type=float, default=None, help="flight time per task, s (default 1.0; quick 0.2)")
    ap.add_argument("--update-hz", type=float, default=None,
                    help="gain update rate of the time-varying methods, Hz (default 10; quick 20); "
                         "J = duration × rate")
    ap.add_argument("--iters", type=int, default=None, help="Adam iterations (default 12; quick 4)")
    ap.add_argument("--lr", type=float, default=0.1, help="Adam learning rate on log-gains (default 0.1)")
    ap.add_argument("--perturb", type=float, default=0.4, help="initial log-gain perturbation std (default 0.4)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tasks and the initial gains (default 0)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: on a small shared machine more threads slow tiny ops)")
    ap.add_argument("--out", default="outputs/table1", help="output folder (default outputs/table1)")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    args = ap.parse_args(argv)
    quick = {"tasks": 2, "duration": 0.2, "update_hz": 20.0, "iters": 4}
    full = {"tasks": 4, "duration": 1.0, "update_hz": 10.0, "iters": 12}
    for k, v in (quick if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    for name in ("tasks", "iters"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if not (args.duration > 0 and args.update_hz > 0 and args.lr > 0 and args.threads >= 1):
        ap.error("--duration, --update-hz, --lr must be > 0 and --threads >= 1")

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    tasks, J, state, results = run(args)
    md = table(results, tasks.batch)
    log.info("\nTable I analogue: %d tasks, %.2f s flights, %d Adam iterations, %d thread(s)\n\n%s\n",
             tasks.batch, args.duration, args.iters, args.threads, md)
    path = write_outputs(args.out, state, md)
    log.info("wrote %s, table1.md and curves.csv; total %.1f s", path, time.perf_counter() - t_start)
    r = results
    print(f"adj_fixed_over_dt_fixed={r['adj_fixed']['wall'] / r['dt_fixed']['wall']:.3f} "
          f"ctg_over_adj_adaptive={r['dt_adaptive_ctg']['wall'] / r['adj_adaptive']['wall']:.3f} "
          f"rmse_adj_adaptive={r['adj_adaptive']['rmse']:.4f} rmse_adj_fixed={r['adj_fixed']['rmse']:.4f} "
          f"rmse_dt_base={r['dt_base']['rmse']:.4f} rmse_dt_history={r['dt_adaptive_history']['rmse']:.4f}")


if __name__ == "__main__":
    main()
