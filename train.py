"""Train: direct gain tuning or MetaTune policy training (Hydra app; ``--help`` lists the groups).

    python train.py experiment=quick
    python train.py mode=adj_fixed trainer.steps=100 task.speed=[3,4]
    python train.py trainer.resume=<run dir>            # continue it with the settings it was started with

Ends with one line: ``final: mode=<mode> rmse_init=<m> rmse_val=<m> steps=<n> artefact=<path>``
(``rmse_val``: the validation RMSE of what was exported, the best validation's unless
``trainer.export=last``; the log names its step).

Before Hydra writes anything into the run dir (``training.run_dir.RunDirGuard``, a Hydra
callback) the run dir is claimed: it must be writable, no other training may be running in
it (a lock held for the process's lifetime), and one that already holds a run
(``checkpoint.pt``, ``artefact.pt`` or ``tb/`` events) is refused unless ``trainer.resume``
continues it or ``trainer.overwrite=true`` replaces it. Then, before anything is built
(:func:`preflight`): unknown keys and bad values are refused, temporary files of an
interrupted write are removed, a resumed run's checkpoint is read (plain data only) and its
config, with the settings given on the command line, becomes this run's (a change that
would change the result is refused, listing the keys), and the memory the run needs is
compared with what the machine has. The trainer is then built in full; only then are an
overwritten run's files removed and ``.hydra/`` written (Hydra's own writing of it is off,
``hydra.output_subdir: null``, so a refused run never rewrites another run's files; a
resume writes its files to ``.hydra/resume_<time>/``).

Exit codes: 0 done (or stopped by ``trainer.stop_after``); 2 a user error (bad config value or
key, an unusable run dir, an unreadable checkpoint, a resume with other settings, a run that
does not fit in memory), one log line on stderr; 1 the run failed (non-finite parameters,
nothing to export, a write that failed: disk full), one line saying why and what is kept;
130 Ctrl-C: the state at the last step boundary is checkpointed (resume it), one line.
Anything else is a bug and keeps its traceback. A Hydra multirun (``-m``) runs every job whatever
an earlier one ended with, then logs one summary line and writes ``multirun_summary.json`` into the
sweep dir (``metatune_torch.multirun``).
"""
from __future__ import annotations

import logging
import os
import shutil
import time

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

from metatune_torch.training.build import build_trainer
from metatune_torch.training.checkpoint import (NAME, RESUME_MAY_CHANGE, RunDirError, clean_temp_files, load_checkpoint,
                                                protect_run_dir)
from metatune_torch.artefact import write_atomic
from metatune_torch.multirun import Jobs
from metatune_torch.training.distributed import init_from_env, shutdown
from metatune_torch.training.preflight import (check_exportable, check_init_from, check_memory, check_ranges,
                                               check_unknown_keys, config_structure, resume_config)
from metatune_torch.training.run_dir import guard_run_dir
from metatune_torch.training.trainer import check_config, resume_diff

log = logging.getLogger("train")
CONF = os.path.join(os.path.dirname(os.path.abspath(__file__)), "conf")


def preflight(cfg: DictConfig, out_dir: str, rank: int = 0, overrides=(), world: int = 1) -> dict:
    """Every check before the loop, the tasks or the TensorBoard writer exist (raises
    ``ValueError`` naming the field or the file). ``overrides``: the command line's (Hydra's
    ``overrides.task``), which a resume applies to its checkpoint's config. Returns
    ``{"config": what to build, "replace": what trainer.overwrite will remove, "run_dir"}``;
    rank 0 holds the run dir's lock from here on."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    structure = config_structure(CONF)
    check_unknown_keys(plain, structure)
    check_config(plain)
    t = plain.get("trainer", {})
    resume, overwrite = t.get("resume"), t.get("overwrite") is True
    run_dir = resume or out_dir
    if rank == 0:
        replace = guard_run_dir(out_dir, resume, overwrite)
        clean_temp_files(run_dir)
    else:  # rank 0 claims the run dir for all ranks
        replace = protect_run_dir(run_dir, resume, overwrite, include_tb=True, remove=False)
    if resume:
        ck = load_checkpoint(resume)
        if ck["config"]:
            local = os.environ.get("LOCAL_RANK") if world > 1 else None
            plain = resume_config(ck["config"], plain, overrides, structure, local)
            diff = resume_diff(ck, plain, None)  # the config; the trainer compares the facts it derives
            if diff:
                raise ValueError(f"trainer.resume={resume}: the run was started with other settings, which would "
                                 f"change its result: {'; '.join(diff)} (only {', '.join(RESUME_MAY_CHANGE)} may "
                                 "change on resume)")
            check_config(plain)
            cfg = OmegaConf.create(plain)
    check_ranges(plain)
    check_exportable(plain)
    check_init_from(plain)
    check_memory(plain, world)
    return {"config": cfg, "replace": replace, "run_dir": run_dir}


def _write_text(path: str, text: str):
    """Write ``path`` whole or not at all (``artefact.write_atomic``)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_atomic(path, text.encode("utf-8"))


def write_hydra_files(out_dir: str, cfg: DictConfig, resumed: bool):
    """What Hydra writes to ``.hydra/`` (config, hydra, overrides), once the run can start; a
    resume keeps the run's own and writes to ``.hydra/resume_<time>/``."""
    hc = HydraConfig.get()
    if hc.output_subdir is not None:  # set on the command line: Hydra has written them itself
        return
    sub = os.path.join(out_dir, ".hydra")
    if resumed and os.path.exists(os.path.join(sub, "config.yaml")):
        sub = os.path.join(sub, "resume_" + time.strftime("%Y-%m-%d_%H-%M-%S"))
    for name, node in (("config.yaml", cfg), ("hydra.yaml", OmegaConf.create({"hydra": hc})),
                       ("overrides.yaml", hc.overrides.task)):
        _write_text(os.path.join(sub, name), OmegaConf.to_yaml(node))


def _tb_files(run_dir: str) -> set:
    tb = os.path.join(run_dir, "tb")
    return {os.path.join(r, f) for r, _, files in os.walk(tb) for f in files}


def _remove_new_tb_files(run_dir: str, before: set):
    """A build that failed leaves no events file of its own behind (in a fresh run dir it would
    read as a run there; in an overwritten one it would change the old run's tb/)."""
    for p in _tb_files(run_dir) - before:
        try:
            os.unlink(p)
        except OSError:
            pass
    tb = os.path.join(run_dir, "tb")
    if not before and os.path.isdir(tb):
        shutil.rmtree(tb, ignore_errors=True)


def _out_of_memory(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or (isinstance(e, RuntimeError) and "alloc" in str(e).lower()
                                          and "memory" in str(e).lower())


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:300]


def _kept(trainer) -> str:
    path = os.path.join(trainer.out_dir, NAME)
    if trainer.checkpoint_step is None:
        return "no checkpoint was written"
    return f"{path} holds step {trainer.checkpoint_step}; continue with trainer.resume={trainer.out_dir}"


def train(cfg: DictConfig, out_dir: str):
    """One training job: ``(exit code, why, rmse_val)`` (see the module docstring for the codes;
    ``why`` is the one line logged for a failed job, '' for 0). Never raises ``SystemExit``, so a
    multirun goes on after a failed job (``metatune_torch.multirun``)."""
    nan = float("nan")
    with open_dict(cfg):
        cfg.device = init_from_env(cfg.device)  # joins the process group under torchrun
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    hc = HydraConfig.get()
    try:
        try:
            plan = preflight(cfg, out_dir, rank, list(hc.overrides.task), world)
            tb_before = _tb_files(plan["run_dir"])
            try:
                trainer = build_trainer(plan["config"], out_dir)
            except BaseException:  # build_trainer opens the TensorBoard writer before the trainer is done
                if rank == 0:
                    _remove_new_tb_files(plan["run_dir"], tb_before)
                raise
            if trainer.rank == 0:
                write_hydra_files(out_dir, plan["config"], bool(plan["config"].trainer.resume))
                trainer.replace = plan["replace"]  # with tb/, which only preflight could judge
        except RunDirError as e:
            return 2, str(e), nan
        except (ValueError, TypeError) as e:
            return 2, f"bad configuration: {e}", nan
        except OSError as e:
            where = f": {e.filename}" if getattr(e, "filename", None) else ""
            return 2, f"hydra.run.dir={out_dir}: cannot write there ({e.strerror or _first_line(e)}{where})", nan
        except (MemoryError, RuntimeError) as e:
            if not _out_of_memory(e):
                raise
            return 2, (f"bad configuration: out of memory while building the run ({_first_line(e)}): shorten "
                       "task.duration or lower trainer.batch / trainer.val_batch"), nan
        try:
            res = trainer.fit()
        except OSError as e:
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            return 1, (f"the run stopped at step {trainer.step}: a write failed ({where}"
                       f"{e.strerror or _first_line(e)}); {_kept(trainer)}"), nan
        except (MemoryError, RuntimeError) as e:
            if not _out_of_memory(e):
                raise
            return 1, f"the run stopped at step {trainer.step}: out of memory ({_first_line(e)}); {_kept(trainer)}", nan
    except KeyboardInterrupt:
        return 130, "interrupted (Ctrl-C) before training started; nothing was trained", nan
    finally:
        shutdown()
    if "interrupted" in res:
        if not res["interrupted"]["took_over"]:
            return 130, (f"interrupted (Ctrl-C) before the first step; the previous run in {res['out_dir']} is "
                         "as it was"), nan
        return 130, (f"interrupted (Ctrl-C) at step {res['steps']} of {plan['config'].trainer.steps}: "
                     f"{_kept(trainer)}"), nan
    if trainer.rank != 0:
        return 0, "", res["rmse_val"]
    if not res["finished"] and "refused" not in res:
        log.info("stopped at step %d of %d (trainer.stop_after); continue with trainer.resume=%s",
                 res["steps"], plan["config"].trainer.steps, res["out_dir"])
    art = res.get("artefact", "none")
    print(f"final: mode={res['mode']} rmse_init={res['rmse_init']:.4f} rmse_val={res['rmse_val']:.4f} "
          f"steps={res['steps']} artefact={art}", flush=True)
    if "refused" in res:  # the trainer has logged why, in one line
        return 1, "", nan
    return 0, "", res["rmse_val"]


JOBS = Jobs(log)   # the jobs this process runs (one, or a multirun's): metatune_torch.multirun


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """The Hydra task: :func:`train`, recorded in ``JOBS``; the process exits after the last job."""
    return JOBS.run(train, cfg)


if __name__ == "__main__":
    JOBS.exit(main)
