"""Helpers shared by the benchmark scripts (timing, saved-tensor memory, task batches)."""
from __future__ import annotations

import logging
import statistics
import sys
import time

import torch


def setup(threads: int):
    """Logging to stdout (so the final summary line really is last) and the thread count."""
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    torch.set_num_threads(threads)


def timed(fn, repeats: int = 1):
    """Median wall time (s) of ``fn()`` over ``repeats`` runs, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def clock(fn, repeats: int = 1):
    """Median wall and CPU seconds of ``fn()`` over ``repeats`` runs, and the last result.
    CPU time is this process's: it leaves out time a shared VM's hypervisor steals (and
    the child processes a compiler runs, which wall time includes)."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), out


class SavedTensorBytes:
    """Bytes held for the backward pass: every tensor saved by autograd (or by a custom
    Function's ``save_for_backward``) during the ``with`` block, each storage counted
    once. It is the memory a gradient method keeps alive between forward and backward."""

    def __enter__(self):
        self.storages = {}

        def pack(t):
            s = t.untyped_storage()
            self.storages[s.data_ptr()] = s.nbytes()
            return t

        self._ctx = torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)

    @property
    def nbytes(self) -> int:
        return sum(self.storages.values())


def first_call_overhead(fn):
    """Wall seconds the first call of ``fn()`` takes beyond a second, steady one: the
    compile time of a lazily compiling ``fn`` (torch.compile, jax.jit). Wall time, since
    compilers may work in child processes that this process's CPU time leaves out."""
    first, _, _ = clock(fn)
    steady, _, _ = clock(fn)
    return first - steady


def interleaved_cpu(jobs: dict, rounds: int) -> dict:
    """Median CPU seconds per job over ``rounds`` rounds, each round running every job of
    ``jobs`` (name -> callable) once in order, so that a slow or fast spell of a shared
    machine spreads over all jobs instead of favouring one. Warm the jobs up first."""
    times = {name: [] for name in jobs}
    for _ in range(rounds):
        for name, fn in jobs.items():
            times[name].append(clock(fn)[1])
    return {name: statistics.median(t) for name, t in times.items()}
