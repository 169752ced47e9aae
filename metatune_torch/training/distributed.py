"""Process-group set-up for multi-process training under ``torchrun``.

``torchrun --nproc_per_node=P train.py ...`` sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``
and the rendezvous address; :func:`init_from_env` then joins the group with gloo on CPU
or nccl on CUDA, and places each rank on its own GPU (``cuda`` -> ``cuda:LOCAL_RANK``).
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist


def world_size_from_env() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_from_env(device: str) -> str:
    """Join the process group if launched by torchrun; returns the device for this rank."""
    if world_size_from_env() <= 1 or dist.is_initialized():
        return device
    cuda = device.startswith("cuda")
    if cuda and device == "cuda":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    if cuda:
        torch.cuda.set_device(torch.device(device))
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    return device


def shutdown():
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
