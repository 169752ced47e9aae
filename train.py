"""Train: direct gain tuning or MetaTune policy training (Hydra app; ``--help`` lists the groups).

    python train.py experiment=quick
    python train.py mode=adj_fixed trainer.steps=100 task.speed=[3,4]

Ends with one line: ``final: mode=<mode> rmse_init=<m> rmse_val=<m> steps=<n> artefact=<path>``.

Before anything is built (:func:`preflight`): the config's values are checked
(``trainer.check_config``), the run dir is protected (one that already holds a run, i.e.
``checkpoint.pt``, ``artefact.pt`` or ``tb/`` events, is refused unless ``trainer.resume``
continues it or ``trainer.overwrite=true`` replaces it), temporary files of an interrupted
write are removed, and a resumed run's checkpoint is read (plain data only) and compared
with the config: a change that would change the result is refused, listing the keys.

Exit codes: 0 done (or stopped by ``trainer.stop_after``); 2 a user error (bad config
value, protected run dir, unreadable checkpoint, a resume with other settings), one log
line; 1 the run failed (non-finite parameters, or nothing to export: non-finite
validation RMSE or every validation task crashed), one line saying why. Anything else is
a bug and keeps its traceback.
"""
from __future__ import annotations

import logging
import os
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

from metatune_torch.training.build import build_trainer
from metatune_torch.training.checkpoint import RESUME_MAY_CHANGE, clean_temp_files, load_checkpoint, protect_run_dir
from metatune_torch.training.distributed import init_from_env, shutdown
from metatune_torch.training.trainer import check_config, resume_diff

log = logging.getLogger("train")


def preflight(cfg: DictConfig, out_dir: str, rank: int = 0):
    """Every cheap check, before the loop, the tasks or the TensorBoard writer exist (raises
    ``ValueError`` naming the field or the file)."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    check_config(plain)
    t = plain.get("trainer", {})
    resume, overwrite = t.get("resume"), bool(t.get("overwrite", False))
    run_dir = resume or out_dir
    protect_run_dir(run_dir, resume, overwrite, include_tb=True, remove=rank == 0)
    if rank == 0 and os.path.isdir(run_dir):
        clean_temp_files(run_dir)
    if resume:
        ck = load_checkpoint(resume)
        diff = resume_diff(ck, plain, {})
        if diff:
            raise ValueError(f"trainer.resume={resume}: the run was started with other settings, which would "
                             f"change its result: {'; '.join(diff)} (only {', '.join(RESUME_MAY_CHANGE)} may change "
                             "on resume)")


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    with open_dict(cfg):
        cfg.device = init_from_env(cfg.device)  # joins the process group under torchrun
    rank = int(os.environ.get("RANK", "0"))
    try:
        out_dir = HydraConfig.get().runtime.output_dir
        preflight(cfg, out_dir, rank)
        trainer = build_trainer(cfg, out_dir)
    except (ValueError, TypeError) as e:
        log.error("bad configuration: %s", e)
        shutdown()
        sys.exit(2)
    try:
        res = trainer.fit()
    finally:
        shutdown()
    if trainer.rank != 0:
        return res["rmse_val"]
    if not res["finished"] and "refused" not in res:
        log.info("stopped at step %d of %d (trainer.stop_after); continue with trainer.resume=%s",
                 res["steps"], cfg.trainer.steps, res["out_dir"])
    art = res.get("artefact", "none")
    print(f"final: mode={res['mode']} rmse_init={res['rmse_init']:.4f} rmse_val={res['rmse_val']:.4f} "
          f"steps={res['steps']} artefact={art}", flush=True)
    if "refused" in res:  # the trainer has logged why, in one line
        sys.exit(1)
    return res["rmse_val"]


if __name__ == "__main__":
    main()
