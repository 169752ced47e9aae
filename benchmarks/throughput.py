"""Task-steps per second of forward + adjoint backward vs batch size, on one device.

For B in 1 … 4096 (powers of 4 by default) it times one loss + gradient of a fixed-gain
rollout of N steps and prints task-steps/s = B·N / time; it ends with one line::

    throughput: device=<d> best_B=<B> task_steps_per_s=<x>

Run: ``python benchmarks/throughput.py [--device cuda] [--steps 200] [--path eager|compiled]``.
"""
from __future__ import annotations

import argparse
import logging

import torch

from _common import setup, timed
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.gains import default_gains
from metatune_torch.tasks import TaskDistribution

log = logging.getLogger("throughput")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--steps", type=int, default=200, help="horizon N (control steps of 5 ms)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--path", default="eager", help="step engine: eager | compiled")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args(argv)
    setup(args.threads)
    dtype = getattr(torch, args.dtype)
    dev = torch.device(args.device)
    loop = ClosedLoop.default()
    rows, best = [], (None, 0.0)
    for B in args.batches:
        tasks = TaskDistribution(duration=args.steps * 0.005).sample(B, seed=0, dtype=dtype, device=dev)

        def run():
            g = default_gains(B, 1, dtype, dev).requires_grad_()
            loss, _ = adjoint_loss(loop, g, *tasks.inputs(), path=args.path)
            loss.mean().backward()
            if dev.type == "cuda":
                torch.cuda.synchronize()

        run()  # warm-up (and compilation for path=compiled)
        t, _ = timed(run)
        rate = B * args.steps / t
        rows.append(f"| {B} | {t:.3f} | {rate:,.0f} |")
        log.info("B=%d: %.3f s, %.0f task-steps/s", B, t, rate)
        if rate > best[1]:
            best = (B, rate)
    log.info("\nN = %d steps, %s, %s, path %s\n\n| B | loss+grad [s] | task-steps/s |\n|---|---|---|\n%s",
             args.steps, args.dtype, dev, args.path, "\n".join(rows))
    print(f"throughput: device={dev} best_B={best[0]} task_steps_per_s={best[1]:.0f}")


if __name__ == "__main__":
    main()
