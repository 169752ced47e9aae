"""Two CPU processes with gloo take the same policy update as one process on the union
of their tasks."""
from __future__ import annotations

import os

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from test_training import compose_cfg
from metatune_torch.training.build import build_trainer

# float64: the two ranks sum the same per-task gradients in another order; in float32 that
# order alone moves the result by ~1e-7, which would hide a real difference of that size
OVERRIDES = ["mode=metatune", "trainer.steps=1", "trainer.batch=4", "seed=5", "dtype=float64"]


def _worker(rank, world, store, out_dir, result_path):
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        trainer = build_trainer(compose_cfg(*OVERRIDES), out_dir)
        trainer.fit()
        torch.save([p.detach() for p in trainer.tunable.parameters()], f"{result_path}.{rank}")
    finally:
        dist.destroy_process_group()


def test_two_gloo_ranks_equal_one_process_on_the_union(tmp_path):
    single = build_trainer(compose_cfg(*OVERRIDES), str(tmp_path / "single"))
    single.fit()
    expected = [p.detach() for p in single.tunable.parameters()]
    result = str(tmp_path / "params")
    mp.spawn(_worker, args=(2, str(tmp_path / "store"), str(tmp_path / "ddp"), result), nprocs=2, join=True)
    for rank in (0, 1):
        got = torch.load(f"{result}.{rank}")
        for a, b in zip(got, expected):
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-7), (rank, (a - b).abs().max().item())
    # the update is not trivially zero
    init = build_trainer(compose_cfg(*OVERRIDES), str(tmp_path / "init"))
    assert any((a - b).abs().max() > 1e-6 for a, b in zip(expected, init.tunable.parameters()))
    assert os.path.isfile(tmp_path / "ddp" / "checkpoint.pt")  # written by rank 0
