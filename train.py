"""Train: direct gain tuning or MetaTune policy training (Hydra app; ``--help`` lists the groups).

    python train.py experiment=quick
    python train.py mode=adj_fixed trainer.steps=100 task.speed=[3,4]

Ends with one line: ``final: mode=<mode> rmse_init=<m> rmse_val=<m> steps=<n> artefact=<path>``.
"""
from __future__ import annotations

import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

from metatune_torch.training.build import build_trainer
from metatune_torch.training.distributed import init_from_env, shutdown

log = logging.getLogger("train")


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with open_dict(cfg):
        cfg.device = init_from_env(cfg.device)  # joins the process group under torchrun
    try:
        trainer = build_trainer(cfg, HydraConfig.get().runtime.output_dir)
    except (ValueError, TypeError) as e:
        log.error("bad configuration: %s", e)
        sys.exit(2)
    try:
        res = trainer.fit()
    finally:
        shutdown()
    if trainer.rank != 0:
        return res["rmse_val"]
    if not res["finished"]:
        log.info("stopped at step %d of %d (trainer.stop_after); continue with trainer.resume=%s",
                 res["steps"], cfg.trainer.steps, res["out_dir"])
    art = res.get("artefact", "none")
    print(f"final: mode={res['mode']} rmse_init={res['rmse_init']:.4f} rmse_val={res['rmse_val']:.4f} "
          f"steps={res['steps']} artefact={art}", flush=True)
    return res["rmse_val"]


if __name__ == "__main__":
    main()
