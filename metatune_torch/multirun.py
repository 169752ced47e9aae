"""Exit codes of a Hydra app that runs one job or a multirun (``evaluate.py``; ``train.py`` can
use the same).

A task function that raises ``SystemExit`` ends a Hydra multirun at that job (Hydra's
launcher catches ``Exception`` only), so the later jobs never run. Here the task function
returns its code instead and :class:`Jobs` records it; after Hydra returns, :meth:`Jobs.exit`
exits the process with

* a single run: the job's own code;
* a multirun: 0 when every job ended 0, else the failed jobs' code when they agree, 1 when
  they differ; first one summary line, ``multirun: <n> job(s) run, <k> failed: #<job> exit
  <code> (<overrides>): <why>; ...`` (ERROR when one failed), and
  ``<sweep dir>/multirun_summary.json`` listing every job (number, overrides, run dir, exit
  code, why).

A job's error that is a bug (any exception the app did not turn into a code) keeps its
traceback and ends a single run as before; in a multirun it is logged with its traceback,
counted as exit 1 and the next job runs. Ctrl-C (a job returning 130, or a
``KeyboardInterrupt``) stops a multirun: the summary covers the jobs run, exit 130.
"""
from __future__ import annotations

import json
import logging
import os
import sys
from typing import Callable, List, Optional


class Job:
    """How one task-function call ended: Hydra's job number (None in a single run), its
    overrides, run dir, exit code and the one line saying why ('' for 0)."""

    def __init__(self, num: Optional[int], overrides: str, output_dir: str, code: int, why: str, multirun: bool,
                 sweep_dir: Optional[str] = None):
        self.num, self.overrides, self.output_dir = num, overrides, output_dir
        self.code, self.why, self.multirun, self.sweep_dir = code, why, multirun, sweep_dir


class Jobs:
    """The jobs one process ran (one, or a multirun's), see the module docstring; ``log`` is
    the app's logger (the jobs' lines and the summary go to it)."""

    def __init__(self, log: logging.Logger):
        self.log = log
        self.done: List[Job] = []

    def run(self, body: Callable, cfg):
        """Run ``body(cfg, output_dir) -> (code, why[, value])`` as the Hydra task: log ``why``
        (ERROR; WARNING for 130, Ctrl-C), record the job, return ``value`` (default: the code;
        what a Hydra sweeper that optimises reads, so an app whose value is a metric returns a
        third element, NaN for a failed job). Never raises ``SystemExit``."""
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode
        from hydra.utils import to_absolute_path

        hc = HydraConfig.get()
        multirun = hc.mode == RunMode.MULTIRUN
        out = hc.runtime.output_dir
        try:
            res = body(cfg, out)
        except Exception:  # noqa: BLE001 - a bug: a single run keeps its traceback; a multirun goes on
            if not multirun:
                raise
            self.log.exception("job #%s: unexpected error (a bug, traceback above); going on with the next job",
                               hc.job.num)
            res = (1, "unexpected error (a bug: traceback in its log)", None)
        code, why = res[0], res[1]
        if why:  # Ctrl-C is the user's doing, not an error
            self.log.log(logging.WARNING if code == 130 else logging.ERROR, "%s", why)
        self.done.append(Job(hc.job.num if multirun else None, " ".join(hc.overrides.task), out, code, why,
                             multirun, to_absolute_path(hc.sweep.dir) if multirun else None))
        if code == 130 and multirun:
            raise KeyboardInterrupt  # Ctrl-C stops the multirun too (finish() reports what ran)
        return res[2] if len(res) > 2 else code

    def finish(self, interrupted: bool = False) -> int:
        """The process's exit code; after a multirun, logs the summary line and writes
        ``multirun_summary.json`` into the sweep dir."""
        jobs = self.done
        if not jobs:
            return 130 if interrupted else 0
        if not jobs[0].multirun:
            return jobs[0].code
        failed = [j for j in jobs if j.code != 0]
        line = f"multirun: {len(jobs)} job(s) run, {len(failed)} failed"
        if interrupted:
            line += ", stopped by Ctrl-C"
        if failed:
            line += ": " + "; ".join(f"#{j.num} exit {j.code} ({j.overrides or 'no overrides'}): {j.why}"
                                     for j in failed)
            self.log.error("%s", line)
        else:
            self.log.info("%s", line)
        if jobs[0].sweep_dir:
            with open(os.path.join(jobs[0].sweep_dir, "multirun_summary.json"), "w") as f:
                json.dump({"interrupted": interrupted,
                           "jobs": [{"num": j.num, "overrides": j.overrides, "dir": j.output_dir, "exit": j.code,
                                     "why": j.why} for j in jobs]}, f, indent=2)
        if interrupted:
            return 130
        codes = {j.code for j in failed}
        return 0 if not failed else (codes.pop() if len(codes) == 1 else 1)

    def exit(self, hydra_main: Callable[[], object]):
        """Call the ``@hydra.main`` function, then ``sys.exit`` with :meth:`finish`'s code."""
        try:
            hydra_main()
            stopped = False
        except KeyboardInterrupt:
            stopped = True
        sys.exit(self.finish(interrupted=stopped))
