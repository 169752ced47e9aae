"""Memory of a training process against ``training.preflight.memory_estimate``, the figure
``train.py`` refuses a run on before allocating it (a run that does not fit the machine's
available memory is one line naming the settings that drive it, exit 2).

For each (mode, path, dtype, B, val B, N) it runs a fresh process that builds the trainer
and fits one step plus validation, and takes its peak RSS above that of the same process
built for a 2-task, 20-step run (imports, kernels and other fixed costs cancel; the compiled
path is measured with its compile cache warm). One step (``trainer.stop_after=1``), so
nothing is exported. It prints
the estimate, the measurement and their ratio, and ends with one line::

    train_memory: configs=<n> min_ratio=<estimate/measured> max_ratio=<estimate/measured>

Run: ``python benchmarks/train_memory.py [--quick]``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import json, resource, sys, tempfile
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from metatune_torch.training.build import build_trainer
from metatune_torch.training.preflight import memory_estimate
ov = json.loads(sys.argv[1])
with initialize_config_dir(config_dir=sys.argv[2], version_base="1.3"):
    cfg = compose(config_name="train", overrides=ov)
est = memory_estimate(OmegaConf.to_container(cfg, resolve=True))
build_trainer(cfg, tempfile.mkdtemp()).fit()
print(json.dumps({"peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "est": est["total"]}))
"""


def measure(mode, path, dtype, B, VB, N, dt=0.005, warm=False):
    """``{"peak", "est"}`` of a fresh process; ``warm``: after a first one that filled the
    compile cache for these shapes (a cold compile's own peak varies by hundreds of MB)."""
    if warm:
        measure(mode, path, dtype, B, VB, N, dt)
    ov = [f"mode={mode}", f"trainer.path={path}", f"dtype={dtype}", f"trainer.batch={B}", f"trainer.val_batch={VB}",
          f"task.duration={N * dt}", "trainer.steps=2", "trainer.stop_after=1", "trainer.val_every=1",
          "trainer.checkpoint_every=1", "logger=none", "trainer.progress=false", "threads=1"]
    r = subprocess.run([sys.executable, "-c", CHILD, json.dumps(ov), os.path.join(ROOT, "conf")], cwd=ROOT,
                       capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"train_memory: {' '.join(ov)} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="two configurations only")
    args = ap.parse_args(argv)
    grid = [("adj_fixed", "eager", "float32", 128, 16, 200), ("adj_fixed", "eager", "float32", 32, 16, 800),
            ("metatune", "eager", "float32", 128, 16, 200), ("adj_fixed", "eager", "float64", 128, 16, 200),
            ("adj_fixed", "eager", "float32", 16, 128, 200), ("adj_adaptive", "eager", "float32", 128, 16, 200),
            ("adj_fixed", "compiled", "float32", 128, 16, 200), ("metatune", "compiled", "float32", 128, 16, 200)]
    if args.quick:
        grid = grid[:2]
    ratios = []
    print(f"{'mode':<13}{'path':<10}{'dtype':<9}{'B':>6}{'val B':>7}{'N':>6}{'estimate MB':>13}{'measured MB':>13}"
          f"{'ratio':>7}")
    for mode, path, dtype, B, VB, N in grid:
        base = measure(mode, path, dtype, 2, 2, 20, warm=path == "compiled")
        m = measure(mode, path, dtype, B, VB, N, warm=path == "compiled")
        got, est = m["peak"] - base["peak"], m["est"] - base["est"]
        ratios.append(est / got)
        print(f"{mode:<13}{path:<10}{dtype:<9}{B:>6}{VB:>7}{N:>6}{est / 1e6:>13.1f}{got / 1e6:>13.1f}{est / got:>7.2f}",
              flush=True)
    print(f"train_memory: configs={len(ratios)} min_ratio={min(ratios):.2f} max_ratio={max(ratios):.2f}")


if __name__ == "__main__":
    main()
