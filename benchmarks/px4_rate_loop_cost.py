"""What PX4's rate loop in the training model costs (``ClosedLoop.default(px4_rate_loop=...)``).

For B tasks × N steps (float32, CPU, one thread by default) and each step engine in
``--paths`` (default ``eager``; ``compiled`` compiles first, cold compile reported apart), it
times the forward rollout and loss + gradient (adjoint) of the default loop and of the loop
with the option (``PX4RateLoop()``: one rate-loop substep per 5 ms step, SIH), interleaved
(``_common.interleaved_cpu``: CPU seconds, so a shared VM's stolen time is left out), and ends
with one line per path::

    px4_rate_loop: path=<p> kernel=<sweep|inductor|n/a> B=<b> N=<n> fwd_ratio=<with / without>
        grad_ratio=<with / without> fwd_s=<with> grad_s=<with> first_call_s=<first loss + gradient, with>

On a machine without AVX-512 the compiled engine runs inductor graphs (``compiled.py``), not
the C++ sweep kernels; the line says which (``kernel``).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from _common import clock, interleaved_cpu, setup  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.px4_rate_loop import PX4RateLoop, px4_tasks  # noqa: E402
from metatune_torch.rollout import rollout  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=400, help="control steps N (5 ms each)")
    ap.add_argument("--paths", nargs="+", default=["eager"], choices=["eager", "compiled"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    setup(args.threads)
    dist = TaskDistribution(duration=args.steps * 0.005)
    cfg = PX4RateLoop()
    tasks = dist.sample(args.batch, seed=0, dtype=torch.float32)
    ptasks = px4_tasks(tasks, cfg)
    loops = {"without": (ClosedLoop.default(), tasks), "with": (ClosedLoop.default(px4_rate_loop=cfg), ptasks)}
    gains = default_gains(args.batch, 1, torch.float32)
    gains[..., 11] = 0.2   # k_Ω,z inside PX4's range
    for path in args.paths:
        jobs = {}
        compile_s = float("nan")
        for name, (loop, t) in loops.items():
            def fwd(loop=loop, t=t):
                return rollout(loop, gains, *t.inputs(), path=path)

            def grad(loop=loop, t=t):
                g = gains.clone().requires_grad_()
                loss, _ = adjoint_loss(loop, g, *t.inputs(), path=path)
                return torch.autograd.grad(loss.sum(), g)[0]
            w0, _, _ = clock(grad)   # warm-up; compiles on the compiled path
            if name == "with":
                compile_s = w0
            jobs[f"{name} fwd"], jobs[f"{name} grad"] = fwd, grad
        cpu = interleaved_cpu(jobs, args.rounds)
        for k, v in cpu.items():
            print(f"| {path} | {k} | {v:.3f} s |")
        kernel = "n/a"
        if path == "compiled":
            kernel = "sweep" if torch.backends.cpu.get_cpu_capability() == "AVX512" else "inductor"
        fr, gr = cpu["with fwd"] / cpu["without fwd"], cpu["with grad"] / cpu["without grad"]
        print(f"px4_rate_loop: path={path} kernel={kernel} B={args.batch} N={args.steps} fwd_ratio={fr:.3f} "
              f"grad_ratio={gr:.3f} fwd_s={cpu['with fwd']:.3f} grad_s={cpu['with grad']:.3f} "
              f"first_call_s={compile_s:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
