"""Peak memory of one evaluation batch per flight and control tick, against the estimate the
grid refuses oversized grids with (``evaluation.grid.BYTES_PER_FLIGHT_TICK``).

Each (flights B, ticks N) runs in a fresh process: the tasks of B flights of N ticks
(``grid.cell_tasks``) and their ``SimBackend.fly`` with the default gains; the growth of the
peak RSS over the process's start (torch imported, nothing built) divided by B·N.

    python benchmarks/eval_memory.py            # B x N = 64 x 2000, 16 x 8000
    python benchmarks/eval_memory.py --quick    # 8 x 1000
"""
from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = """
import resource, sys, torch
torch.set_num_threads(1)
from metatune_torch.artefact import Artefact
from metatune_torch.evaluation.grid import cell_tasks
from metatune_torch.evaluation.sim_backend import SimBackend
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.vehicles import SIH_QUADX
B, N = int(sys.argv[1]), int(sys.argv[2])
art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=0.005, gains=torch.tensor(DEFAULT_GAINS))
cell_tasks([(2.0, 1, "circle_2d")], [0], 2, 0.005)     # first-use costs (lazy imports) before the baseline
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tasks = cell_tasks([(2.0, 1, "circle_2d")] * B, [0], N, 0.005)
r1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
SimBackend().fly(art, tasks)
r2 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print((r1 - r0) * 1024, (r2 - r0) * 1024)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    from metatune_torch.evaluation.grid import BYTES_PER_FLIGHT_TICK

    sizes = [(8, 1000)] if a.quick else [(64, 2000), (16, 8000)]
    for B, N in sizes:
        out = subprocess.run([sys.executable, "-c", CHILD, str(B), str(N)], capture_output=True, text=True, check=True)
        tasks, total = (int(v) for v in out.stdout.split())
        print(f"eval_memory: flights={B} ticks={N} tasks_MB={tasks / 1e6:.1f} peak_MB={total / 1e6:.1f} "
              f"bytes_per_flight_tick={total / (B * N):.0f} estimate={BYTES_PER_FLIGHT_TICK}")


if __name__ == "__main__":
    main()
