"""Atomic, resumable checkpoints of a training run.

``checkpoint.pt`` in the run folder holds the step counter, the tunable's and the
optimizer's state, the history of logged metrics and the config; it is replaced
atomically (write to a temporary file, fsync, rename), so a run killed at any moment
leaves the previous checkpoint intact. Task batches are drawn from ``seed + step``, so
the state above is all a resumed run needs to continue exactly where it stopped.
"""
from __future__ import annotations

import os

import torch

from ..artefact import atomic_save

NAME = "checkpoint.pt"


def save_checkpoint(folder: str, step: int, tunable, optimizer, history: list, config: dict):
    atomic_save({"step": step, "tunable": tunable.state_dict(), "optimizer": optimizer.state_dict(),
                 "history": history, "config": config}, os.path.join(folder, NAME))


def load_checkpoint(folder: str) -> dict:
    path = os.path.join(folder, NAME)
    if not os.path.isfile(path):
        raise ValueError(f"trainer.resume: no {NAME} in {folder!r}")
    return torch.load(path, map_location="cpu", weights_only=False)
