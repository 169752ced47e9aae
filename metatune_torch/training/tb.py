"""TensorBoard scalars and figures for a training run (only where a writer is enabled)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ..gains import GAIN_NAMES  # noqa: E402


class TBLogger:
    """Thin wrapper: ``SummaryWriter`` when enabled, no-op otherwise."""

    def __init__(self, folder: str, enabled: bool = True):
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(folder)

    def scalars(self, step: int, values: dict):
        if self.writer is None:
            return
        for k, v in values.items():
            self.writer.add_scalar(k, v, step)

    def gains(self, step: int, gains):
        """Each gain's mean over tasks (and over time for a schedule/policy): ``gains`` (B, J, 18)."""
        if self.writer is None:
            return
        mean = gains.detach().double().mean((0, 1))
        for name, v in zip(GAIN_NAMES, mean.tolist()):
            self.writer.add_scalar(f"gains/{name}", v, step)

    def figures(self, step: int, ref_pos, pos, gains, dt: float, period_steps: int):
        """Reference vs flown path (x–y and z) of one validation task, and its gains over time."""
        if self.writer is None:
            return
        fig, ax = plt.subplots(1, 2, figsize=(9, 4))
        ax[0].plot(ref_pos[:, 1], ref_pos[:, 0], "k--", label="reference")
        ax[0].plot(pos[:, 1], pos[:, 0], "C0", label="flown")
        ax[0].set_xlabel("east y [m]"), ax[0].set_ylabel("north x [m]"), ax[0].axis("equal"), ax[0].legend()
        t = [i * dt for i in range(ref_pos.shape[0])]
        ax[1].plot(t, -ref_pos[:, 2], "k--"), ax[1].plot(t, -pos[:, 2], "C0")
        ax[1].set_xlabel("t [s]"), ax[1].set_ylabel("altitude −z [m]")
        fig.tight_layout()
        self.writer.add_figure("val/path", fig, step)
        plt.close(fig)
        fig, axes = plt.subplots(3, 6, figsize=(14, 6), sharex=True)
        tj = [j * period_steps * dt for j in range(gains.shape[0])]
        for i, a in enumerate(axes.flat):
            a.step(tj, gains[:, i], where="post")
            a.set_title(GAIN_NAMES[i], fontsize=8)
        fig.tight_layout()
        self.writer.add_figure("val/gains", fig, step)
        plt.close(fig)

    def close(self):
        if self.writer is not None:
            self.writer.close()
