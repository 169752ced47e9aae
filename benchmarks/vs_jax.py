"""This package's compiled loop and adjoint vs a JAX port of the same loop (jit, scan, reverse mode).

The JAX side is ``benchmarks/jax_loop``: a port of ``ClosedLoop.default()`` (plant with rotor
allocation and saturation, motor lag, drag, damping, the delay line and per-task
parameters; measurement; ESO, with the nominal rotor saturation where the torch ESO has
it; the limited SE(3) controller with drag feed-forward; loss; crash masking), one ``lax.scan`` over the steps with a ``jax.checkpoint``-ed, ``vmap``-ed
body, ``jax.jit``, and ``jax.value_and_grad`` w.r.t. the gain schedule. Both sides get the
same ``TaskDistribution(...).sample(B, seed, dtype)`` batch (converted with NumPy).

1. Check (float64, the whole process already pinned to one CPU): on ``B`` = 8 randomised
   tasks of N = 200 steps (half of them started 1 m off the reference, so the thrust,
   tilt and rotor limits bind), for fixed gains (J = 1) and time-varying gains
   (J = N/10), both with random gains, the JAX per-task loss and d(mean healthy loss)/dΘ
   must equal ``adjoint_loss`` (``--check-paths``, default ``eager``) to ``--tol``
   relative (max abs difference / max abs). Exits with status 1 and says which if not.
2. Compile times: JAX's jit of the forward and of loss + gradient, and ours cold (the
   compiled engine's two C++ sweep kernels, traced and built with g++ under a fresh
   ``TORCHINDUCTOR_CACHE_DIR``, where the engine keeps them, at a batch size nothing else in
   this process uses), each as the first call minus a steady one, wall s.
3. Timings (float32, one CPU, ``torch.set_num_threads(1)``), process CPU seconds, medians of
   ``--repeats`` interleaved rounds over all cells and both sides after a warm-up: cells
   B × N = 64×500, 64×2000, 64×4000, 1024×200 with fixed gains and 64×2000 with
   time-varying gains (J = N/10); per cell JAX forward (loss only), JAX loss + gradient,
   ours ``rollout(..., path="compiled")`` and ``adjoint_loss(..., path="compiled")`` + backward.

Prints a Markdown table, the tv/fixed ratios of both sides, and as its last line::

    vs_jax: fwd_ratio_B64=<x> grad_ratio_B64=<x> fwd_ratio_B1024=<x> grad_ratio_B1024=<x> compile_s=<cold s>

(ratios = ours / JAX; B64 at N = 2000, B1024 at N = 200; compile_s = ours, cold, both
graphs). ``--quick``: the same check, then cells 16×250 fixed and time-varying only (the
B64/B1024 ratios then print as nan).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: the check, then B = 16, N = 250 only")
    ap.add_argument("--cpu", type=int, default=None,
                    help="the one CPU to pin the process to (default: the highest-numbered one allowed)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds, median taken (>= 3)")
    ap.add_argument("--check-paths", nargs="+", default=["eager"], choices=["eager", "compiled"],
                    help="engines whose adjoint_loss the JAX port is checked against (default eager)")
    ap.add_argument("--tol", type=float, default=1e-10, help="relative tolerance of the float64 check")
    ap.add_argument("--check-only", action="store_true", help="run the float64 check and stop")
    ap.add_argument("--cache-dir", default=None,
                    help="inductor cache dir (default: a fresh temporary one, so our compile time is cold)")
    args = ap.parse_args(argv)
    if args.repeats < 3:
        ap.error("--repeats must be >= 3")
    return args


ARGS = parse() if __name__ == "__main__" else None
if ARGS is not None:
    # Before jax (and torch) are imported: XLA sizes its thread pools from the CPUs the
    # process may use, and its thread flags alone do not keep jax 0.10 on one CPU.
    ARGS.cpu = max(os.sched_getaffinity(0)) if ARGS.cpu is None else ARGS.cpu
    os.sched_setaffinity(0, {ARGS.cpu})
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = ARGS.cache_dir or tempfile.mkdtemp(prefix="metatune_inductor_")

import logging  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the check runs in float64; float32 inputs stay float32

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import first_call_overhead, interleaved_cpu, setup  # noqa: E402
from jax_loop import JaxLoop, LoopConstants  # noqa: E402
from metatune_torch import layout as L  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.allocation import mix_quad_x  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop, CrashCriteria  # noqa: E402
from metatune_torch.controller import GeometricController  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.rollout import rollout  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402

log = logging.getLogger("vs_jax")
NAN = float("nan")
DT = 0.005


def rel_err(a, b) -> float:
    """max |a − b| / max |b| (0 when both are zero)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale > 0 else float(np.abs(a).max())


def to_jax(*tensors):
    return tuple(jax.device_put(t.detach().cpu().numpy()) for t in tensors)


def torch_loss_and_grad(loop, gains0, inputs, path):
    """Ours: per-task loss (B,), crashed (B,) and d(mean over tasks of the healthy tasks'
    loss)/dΘ by the adjoint, the objective ``JaxLoop.loss_and_grad`` differentiates."""
    gains = gains0.detach().clone().requires_grad_()
    loss, ro = adjoint_loss(loop, gains, *inputs, path=path)
    (g,) = torch.autograd.grad(torch.where(ro.crashed, torch.zeros_like(loss), loss).mean(), gains)
    return loss.detach(), ro.crashed, g


# -- 1. the float64 check ----------------------------------------------------------------------

def check_batch(B=8, N=200, seed=11):
    """``(inputs, [(label, gains)])``: randomised tasks (plants, wind, noise), the second half
    started 1 m off the reference, and random gains, fixed and time-varying."""
    tb = TaskDistribution(duration=N * DT).sample(B, seed=seed, dtype=torch.float64)
    x0 = tb.x0.clone()
    x0[B // 2:, L.X_P] += torch.tensor((1.0, -1.0, 0.5), dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    cases = []
    for label, J in (("fixed", 1), ("time-varying", max(1, N // 10))):
        scale = 0.8 + 0.4 * torch.rand(B, J, L.GAIN_DIM, generator=g, dtype=torch.float64)
        cases.append((label, default_gains(B, J) * scale))
    return (x0, tb.xh0, tb.ref, tb.dist, tb.noise), cases


def branch_activity(loop, gains, inputs):
    """Fractions of steps where the kinks of the loop are active in our rollout: rotor
    saturation, the yaw-torque clamp and the controller's thrust-vector limit."""
    ro = rollout(loop, gains, *inputs)
    B, N = ro.u.shape[:2]
    u = ro.u.reshape(B * N, 4)
    tmax = ro.x[:, :N, L.X_TMAX].reshape(B * N, 1)
    arm, k = loop.dynamics.arm, loop.dynamics.k_yaw
    sat = ((mix_quad_x(u, arm, k, tmax) - mix_quad_x(u, arm, k, None)).abs() > 1e-9).any(-1)
    yaw = u[:, 3].abs() >= loop.controller.limits.yaw_torque_max * (1 - 1e-12)
    # the limited thrust vector against the unlimited one (plus the drag feed-forward it lacks)
    veh = loop.controller.vehicle
    xh, r = ro.xh[:, :N].reshape(B * N, -1), inputs[2].reshape(B * N, -1)
    th = gains[:, torch.arange(N) * gains.shape[1] // N, :12].reshape(B * N, 12)
    F = loop.controller.thrust_vector(xh, r, th)
    F0 = GeometricController(veh, None).thrust_vector(xh, r, th) - veh.drag * r[:, L.R_V]
    lim = ((F - F0).norm(dim=-1) > 1e-9 * F0.norm(dim=-1))
    return {"rotor saturation": sat.double().mean().item(), "yaw clamp": yaw.double().mean().item(),
            "thrust limit": lim.double().mean().item(), "crashed": int(ro.crashed.sum())}


def run_check(loop, jl, paths, tol, B=8, N=200) -> bool:
    inputs, cases = check_batch(B, N)
    log.info("## float64 check: B = %d randomised tasks (tasks %d..%d start 1 m off), N = %d, vs adjoint_loss %s\n",
             B, B // 2, B - 1, N, paths)
    log.info("| gains | path | loss rel. err | forward-only loss rel. err | dL/dΘ rel. err | crashed (ours, JAX) |")
    log.info("|---|---|---|---|---|---|")
    ok, worst = True, 0.0
    for label, gains in cases:
        act = branch_activity(loop, gains, inputs)
        j_loss, j_crashed, j_grad = jl.loss_and_grad(*to_jax(gains, *inputs))
        f_loss, _ = jl.losses(*to_jax(gains, *inputs))
        for path in paths:
            loss, crashed, grad = torch_loss_and_grad(loop, gains, inputs, path)
            keep = ~crashed.numpy()
            e_loss = rel_err(np.asarray(j_loss)[keep], loss.numpy()[keep]) if keep.any() else 0.0
            e_fwd = rel_err(np.asarray(f_loss)[keep], loss.numpy()[keep]) if keep.any() else 0.0
            e_grad = rel_err(j_grad, grad.numpy())
            same_crash = bool((np.asarray(j_crashed) == crashed.numpy()).all())
            worst = max(worst, e_loss, e_fwd, e_grad)
            good = max(e_loss, e_fwd, e_grad) <= tol and same_crash
            ok &= good
            log.info("| %s (J = %d) | %s | %.2e | %.2e | %.2e | %d, %d%s |", label, gains.shape[1], path, e_loss, e_fwd,
                     e_grad, int(crashed.sum()), int(np.asarray(j_crashed).sum()), "" if good else "  **FAIL**")
        log.info("  (%s gains: kinks active in %s of the steps; %d tasks crashed)", label,
                 ", ".join(f"{k} {v:.0%}" for k, v in act.items() if k != "crashed"), act["crashed"])
    log.info("\nworst relative error %.2e (tolerance %.0e)\n", worst, tol)
    return ok


# -- 2./3. compile times and timings -------------------------------------------------------------

class Cell:
    """One B × N timing cell: both sides' inputs and the four timed calls."""

    def __init__(self, loop, jl, batch, n, J, label):
        self.B, self.N, self.J, self.label = batch.ref.shape[0], n, J, label
        self.gains = default_gains(self.B, J, torch.float32)
        self.inputs = (batch.x0, batch.xh0, batch.ref[:, :n].contiguous(), batch.dist[:, :n].contiguous(),
                       batch.noise[:, :n + 1].contiguous())
        self.jargs = to_jax(self.gains, *self.inputs)
        self.loop, self.jl = loop, jl

    @property
    def name(self):
        return f"{self.B}x{self.N} {self.label}"

    def jax_fwd(self):
        return jax.block_until_ready(self.jl.losses(*self.jargs))

    def jax_grad(self):
        return jax.block_until_ready(self.jl.loss_and_grad(*self.jargs))

    def ours_fwd(self):
        return rollout(self.loop, self.gains, *self.inputs, path="compiled")

    def ours_grad(self):
        return torch_loss_and_grad(self.loop, self.gains, self.inputs, "compiled")

    def jobs(self):
        return {(self.name, k): getattr(self, k) for k in ("jax_fwd", "jax_grad", "ours_fwd", "ours_grad")}

    def agreement(self):
        """float32 relative differences (loss, gradient) of the two sides, for the log."""
        j_loss, _, j_grad = self.jax_grad()
        loss, _, grad = self.ours_grad()
        for name, t in (("JAX loss", j_loss), ("JAX gradient", j_grad)):
            if t.dtype != np.float32:
                raise RuntimeError(f"{name} came out {t.dtype}, not float32: a constant promoted the JAX port")
        return rel_err(j_loss, loss.numpy()), rel_err(j_grad, grad.numpy())


def compile_times(loop, jl, B=48, n=100):
    """``{name: s}``: JAX jit of forward and of loss + gradient, and our two compiled kernels
    cold, each the first call minus a steady one at B tasks (a size nothing else uses)."""
    cell = Cell(loop, jl, TaskDistribution(duration=n * DT).sample(B, seed=5, dtype=torch.float32), n, 1, "fixed")
    return {"JAX jit forward": first_call_overhead(cell.jax_fwd),
            "JAX jit loss + gradient": first_call_overhead(cell.jax_grad),
            "ours forward graph (cold)": first_call_overhead(cell.ours_fwd),
            "ours adjoint graph (cold)": first_call_overhead(cell.ours_grad)}


def main(args):
    setup(1)  # logging to stdout and torch.set_num_threads(1)
    logging.getLogger("jax").setLevel(logging.WARNING)
    loop = ClosedLoop.default()
    jl = JaxLoop(LoopConstants.from_closed_loop(loop, CrashCriteria()))
    log.info("vs_jax: pinned to CPU %d (affinity %s), torch %s (%d thread), jax %s on %s, inductor cache %s\n",
             args.cpu, sorted(os.sched_getaffinity(0)), torch.__version__, torch.get_num_threads(), jax.__version__,
             jax.devices()[0].platform, os.environ["TORCHINDUCTOR_CACHE_DIR"])

    def check(paths):
        if paths and not run_check(loop, jl, paths, args.tol):
            log.error("vs_jax: FAILED: the JAX port's loss or gradient differs from adjoint_loss (path %s) by more "
                      "than %.0e relative (table above); no timings taken", " and ".join(paths), args.tol)
            sys.exit(1)

    if args.check_only:
        check(args.check_paths)
        return
    # the compiled engine's first graphs are the cold compile measured next, so the
    # compiled path is checked only after that
    check([p for p in args.check_paths if p == "eager"])
    comp = compile_times(loop, jl)
    check([p for p in args.check_paths if p == "compiled"])
    log.info("## compile times (wall s, first call minus a steady one; one CPU)\n")
    log.info("| what | s |\n|---|---|")
    for k, v in comp.items():
        log.info("| %s | %.1f |", k, v)
    ours_compile = comp["ours forward graph (cold)"] + comp["ours adjoint graph (cold)"]

    if args.quick:
        small = TaskDistribution(duration=250 * DT).sample(16, seed=0, dtype=torch.float32)
        cells = [Cell(loop, jl, small, 250, 1, "fixed"), Cell(loop, jl, small, 250, 25, "time-varying")]
        tv_pair = (cells[0], cells[1])
    else:
        b64 = TaskDistribution(duration=4000 * DT).sample(64, seed=0, dtype=torch.float32)
        b1024 = TaskDistribution(duration=200 * DT).sample(1024, seed=2, dtype=torch.float32)
        cells = [Cell(loop, jl, b64, n, 1, "fixed") for n in (500, 2000, 4000)]
        cells += [Cell(loop, jl, b64, 2000, 200, "time-varying"), Cell(loop, jl, b1024, 200, 1, "fixed")]
        tv_pair = (cells[1], cells[3])

    log.info("\n## warm-up (compiles each shape once) and float32 agreement of the two sides\n")
    jobs = {}
    for cell in cells:
        for fn in cell.jobs().values():
            fn()
        e_loss, e_grad = cell.agreement()
        log.info("%s (J = %d): float32 loss rel. diff %.1e, gradient rel. diff %.1e", cell.name, cell.J, e_loss, e_grad)
        jobs.update(cell.jobs())
    log.info("\n%d interleaved rounds over %d cells x 4 calls ...", args.repeats, len(cells))
    t = interleaved_cpu(jobs, args.repeats)

    log.info("\n## loss and loss + gradient, float32, one CPU: process CPU ms, median of %d rounds\n", args.repeats)
    log.info("| B × N | gains (J) | JAX fwd | JAX loss+grad | ours fwd | ours loss+grad | fwd ratio | grad ratio |")
    log.info("|---|---|---|---|---|---|---|---|")
    ratio = {}
    for cell in cells:
        jf, jg, of, og = (t[(cell.name, k)] for k in ("jax_fwd", "jax_grad", "ours_fwd", "ours_grad"))
        ratio[(cell.B, cell.N, cell.label)] = (of / jf, og / jg)
        log.info("| %d × %d | %s (%d) | %.1f | %.1f | %.1f | %.1f | %.2f | %.2f |", cell.B, cell.N, cell.label, cell.J,
                 1e3 * jf, 1e3 * jg, 1e3 * of, 1e3 * og, of / jf, og / jg)
    log.info("\nratios: ours / JAX (above 1: JAX is faster)")

    fx, tv = tv_pair
    tvr = {k: t[(tv.name, k)] / t[(fx.name, k)] for k in ("jax_fwd", "jax_grad", "ours_fwd", "ours_grad")}
    log.info("tv_over_fixed (%d × %d, J = %d vs 1): jax_fwd=%.3f jax_grad=%.3f ours_fwd=%.3f ours_grad=%.3f",
             fx.B, fx.N, tv.J, tvr["jax_fwd"], tvr["jax_grad"], tvr["ours_fwd"], tvr["ours_grad"])
    r64 = ratio.get((64, 2000, "fixed"), (NAN, NAN))
    r1024 = ratio.get((1024, 200, "fixed"), (NAN, NAN))
    log.info("vs_jax: fwd_ratio_B64=%.3f grad_ratio_B64=%.3f fwd_ratio_B1024=%.3f grad_ratio_B1024=%.3f compile_s=%.1f",
             *r64, *r1024, ours_compile)


if __name__ == "__main__":
    main(ARGS)
