"""Checks of a composed training config that need more than one value at a time, run by
``train.py`` before anything is built (every failure is a one-line ``ValueError`` naming the
setting):

- :func:`unknown_keys`: every key must exist in ``conf/`` (``train.yaml`` and the options
  of its groups) or be a parameter of the ``_target_`` its node names, so ``+foo=1`` or
  ``+policy.foo=1`` is refused instead of being carried silently into the artefact;
- :func:`check_ranges`, :func:`check_exportable`, :func:`check_init_from`: settings whose bad
  values would otherwise surface deep inside the run, or at its end, as a traceback
  (``task.speed``; what an artefact cannot hold; the file ``policy.init_from`` names);
- :func:`check_memory`: what the run will allocate (the tasks and the trajectories, both
  O(B·N), see :func:`memory_estimate`) against the memory this machine has available;
- :func:`resume_config`: the config of a resumed run, its checkpoint's with the settings
  given on the command line, and what of that would change its result.
"""
from __future__ import annotations

import copy
import glob
import inspect
import math
import os

from omegaconf import OmegaConf

HYDRA_KEYS = ("_target_", "_partial_", "_convert_", "_recursive_", "_args_")
MAX_SPEED = 100.0  # m/s: task.speed's upper end; far beyond any quadrotor's flight envelope


# -- the structure of conf/ ----------------------------------------------------------------
def _package(path: str, group: str) -> str:
    """The package a group option's file writes to ('' = the root), from its ``# @package``."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            s = line.strip()
            if not s.startswith("#"):
                break
            if s.startswith("# @package"):
                p = s[len("# @package"):].strip()
                return "" if p == "_global_" else (group if p == "_group_" else p)
    return group


def _merge_keys(tree: dict, node):
    for k, v in node.items():
        if k == "defaults":
            continue
        if isinstance(v, dict):
            sub = tree.get(k)
            if not isinstance(sub, dict):
                sub = tree[k] = {}
            _merge_keys(sub, v)
        elif k not in tree:
            tree[k] = v


def config_structure(conf_dir: str, config_name: str = "train") -> dict:
    """``{"tree": keys of every option of every group at its package, "packages": {group:
    {option: package}}}`` for the primary config ``config_name`` in ``conf_dir``."""
    primary = OmegaConf.to_container(OmegaConf.load(os.path.join(conf_dir, f"{config_name}.yaml")), resolve=False)
    groups = []
    for d in primary.get("defaults", []):
        if isinstance(d, dict):
            groups += [k.split("@")[0].replace("override ", "").strip("/") for k in d]
    tree, packages = {}, {}
    _merge_keys(tree, {k: v for k, v in primary.items() if k != "hydra"})
    for group in groups:
        packages[group] = {}
        for path in sorted(glob.glob(os.path.join(glob.escape(conf_dir), group, "*.yaml"))):
            option = os.path.basename(path)[:-5]
            pkg = _package(path, group)
            packages[group][option] = pkg
            node = OmegaConf.to_container(OmegaConf.load(path), resolve=False) or {}
            target = tree
            for part in [p for p in pkg.split(".") if p]:
                if not isinstance(target.get(part), dict):
                    target[part] = {}
                target = target[part]
            _merge_keys(target, node)
    return {"tree": tree, "packages": packages}


def _target_params(target):
    """``(names, open)``: the keyword parameters the ``_target_`` accepts, and whether it takes
    ``**kwargs`` (then any key goes); ``(set(), False)`` if it does not import (build_trainer
    reports that)."""
    if not isinstance(target, str):
        return set(), False
    try:
        from hydra.utils import get_object
        ps = inspect.signature(get_object(target)).parameters.values()
    except Exception:  # noqa: BLE001 - an unimportable target is build_trainer's to report
        return set(), False
    return ({p.name for p in ps if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)},
            any(p.kind == p.VAR_KEYWORD for p in ps))


def accepted_keys(ref: dict, target=None) -> list:
    """The keys a config node accepts: those ``conf/`` gives it (``ref``) and the keyword
    parameters of the constructor it names (``target``, else ``ref``'s ``_target_``)."""
    params, _ = _target_params(target if target is not None else ref.get("_target_"))
    return sorted((set(ref) | params) - set(HYDRA_KEYS) - {"params"})


def unknown_keys(cfg: dict, structure: dict) -> list:
    """``[(key, the keys accepted at its level)]`` for every key of ``cfg`` (a plain dict) that
    neither ``conf/`` nor the constructor its node names (``_target_``) knows."""
    out = []

    def walk(node, ref, prefix):
        if not isinstance(node, dict) or not isinstance(ref, dict):
            return  # a null in conf/ (e.g. gain_bounds) or a leaf: the value checks judge it
        target = node.get("_target_", ref.get("_target_"))
        if _target_params(target)[1]:
            return  # it takes **kwargs
        accepted = accepted_keys(ref, target)
        for k, v in node.items():
            if k in HYDRA_KEYS or k in accepted:
                if k in ref:
                    walk(v, ref[k], f"{prefix}{k}.")
            else:
                out.append((prefix + k, accepted))

    walk(cfg, structure["tree"], "")
    return out


def check_unknown_keys(cfg: dict, structure: dict):
    bad = unknown_keys(cfg, structure)
    if bad:
        parts = []
        for key, shown in bad:
            where = key.rsplit(".", 1)[0] if "." in key else "the top level"
            parts.append(f"{key} ({where} has {', '.join(shown)})")
        raise ValueError(f"unknown setting{'s' if len(bad) > 1 else ''}: {'; '.join(parts)} "
                         "(python train.py --help lists the settings)")


# -- values that would fail deep inside the run ---------------------------------------------
def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_ranges(cfg: dict):
    """``task.speed`` is two numbers ``0 <= lo <= hi <= MAX_SPEED`` m/s (one number failed to
    unpack deep in the task distribution; 1e9 m/s overflowed the reference in float32)."""
    task = cfg.get("task") or {}
    if "speed" in task:
        sp = task["speed"]
        if not (isinstance(sp, (list, tuple)) and len(sp) == 2 and all(_number(v) for v in sp)
                and 0 <= sp[0] <= sp[1] <= MAX_SPEED):
            raise ValueError(f"task.speed must be [lo, hi] with 0 <= lo <= hi <= {MAX_SPEED:g} m/s, got {sp}")


def check_init_from(cfg: dict):
    """The artefact ``policy.init_from`` names (metatune starts from its gains): read and
    validated here so that any problem with it is reported under that setting's name."""
    path = (cfg.get("policy") or {}).get("init_from")
    if cfg.get("mode") != "metatune" or path is None:
        return
    from ..artefact import load_artefact
    load_artefact(str(path), "policy.init_from")


def check_exportable(cfg: dict):
    """Settings the artefact format cannot hold (``artefact.DT_RANGE``, ``MAX_PERIOD_STEPS``,
    ``MAX_HIDDEN``, where it defines them): refused now, not when the trained run exports."""
    from .. import artefact
    dt, pol = cfg.get("dt"), cfg.get("policy") or {}
    lo_hi = getattr(artefact, "DT_RANGE", None)
    if lo_hi and _number(dt) and not (lo_hi[0] <= dt <= lo_hi[1]):
        raise ValueError(f"dt must lie in [{lo_hi[0]:g}, {lo_hi[1]:g}] s (what an artefact can hold), got {dt}")
    most = getattr(artefact, "MAX_PERIOD_STEPS", None)
    if most and isinstance(pol.get("period_steps"), int) and pol["period_steps"] > most:
        raise ValueError(f"policy.period_steps must be <= {most} (what an artefact can hold), "
                         f"got {pol['period_steps']}")
    most = getattr(artefact, "MAX_HIDDEN", None)
    if most and cfg.get("mode") == "metatune" and isinstance(pol.get("hidden"), int) and pol["hidden"] > most:
        raise ValueError(f"policy.hidden must be <= {most} (what an artefact can hold), got {pol['hidden']}")


# -- memory ---------------------------------------------------------------------------------
def available_memory() -> tuple:
    """``(bytes, where)``: what this process may still allocate on the host: ``MemAvailable``,
    bounded by the cgroup's limit and ``RLIMIT_AS`` where those are set (None if unknown)."""
    avail, where = None, "MemAvailable"
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except OSError:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            pass
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            lim = f.read().strip()
        if lim != "max":
            with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
                free = int(lim) - int(f.read().strip())
            if avail is None or free < avail:
                avail, where = max(free, 0), "the cgroup's memory.max"
    except (OSError, ValueError):
        pass
    try:
        import resource
        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft != resource.RLIM_INFINITY and (avail is None or soft < avail):
            avail, where = soft, "RLIMIT_AS"
    except (ImportError, OSError, ValueError):
        pass
    return avail, where


TASK_FEATURES = 15  # tasks.taylor_features: the reference's Taylor terms the policy reads
# rollout-sized buffers alive at a step's peak, in units of one rollout: a training step's
# rollout and the adjoint's per-step buffers beside it (2), a validation's trajectory and the
# per-step pieces it is assembled from (1.5); measured by benchmarks/train_memory.py (the
# estimate is within a few % of the peak RSS there, eager and compiled)
TRAIN_ROLLOUTS, VAL_ROLLOUTS = 2.0, 1.5


def _cuda_free(device: str):
    try:
        import torch
        if not torch.cuda.is_available():
            return None  # build_trainer reports the device
        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    except (RuntimeError, ValueError):
        return None


def memory_estimate(cfg: dict, world: int = 1):
    """Bytes one training process allocates for its tasks and trajectories, the part that
    grows with B·N, by what drives it: ``{"total", "N", "train", "val", "policy"}`` (None when
    the settings are not numbers: the value checks report those). Per task and step it holds
    the task (reference, wind, noise, features: drawn in float64, then cast) and the rollout
    (x, x̂, u, y, ℓ, θ) in the run's dtype."""
    from .. import layout as L
    from ..policy import N_FEATURES
    task, t = cfg.get("task") or {}, cfg.get("trainer") or {}
    dt, duration = task.get("dt", cfg.get("dt")), task.get("duration")
    B, VB = t.get("batch"), t.get("val_batch")
    if not (_number(dt) and _number(duration) and dt > 0 and isinstance(B, int) and isinstance(VB, int)):
        return None
    N = max(1, int(round(duration / dt)))
    item = 8 if cfg.get("dtype") == "float64" else 4
    task_f = L.REF_DIM + L.DIST_DIM + L.NOISE_DIM + TASK_FEATURES
    roll_f = L.X_DIM + L.XH_DIM + L.U_DIM + L.Y_DIM + 1 + L.GAIN_DIM
    per_task = task_f * (item + 8)  # the cast copy beside the float64 original while it is drawn
    train = N * (B * per_task + (B // max(world, 1)) * roll_f * item * TRAIN_ROLLOUTS)  # all ranks draw the batch
    val = N * VB * (per_task + roll_f * item * VAL_ROLLOUTS)
    policy = 0
    h = (cfg.get("policy") or {}).get("hidden")
    if cfg.get("mode") == "metatune" and isinstance(h, int):  # weights, gradient, Adam's two moments
        policy = 4 * item * (h * (N_FEATURES + 1) + (h + 1) * L.GAIN_DIM)
    return {"total": int(train + val + policy), "N": N, "train": int(train), "val": int(val), "policy": policy}


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.3g} PB"


def check_memory(cfg: dict, world: int = 1, available=None):
    """Refuse a run whose estimated allocation does not fit the memory available, naming the
    settings that drive it (task.duration, dt, trainer.batch, trainer.val_batch,
    policy.hidden, dtype)."""
    est = memory_estimate(cfg, world)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    if available is not None:
        avail, where = available, "given"
    elif str(cfg.get("device", "cpu")).startswith("cuda"):  # the tasks and rollouts live on the GPU
        avail, where, local = _cuda_free(cfg["device"]), f"free on {cfg['device']}", 1
    else:
        avail, where = available_memory()
    if est is None or avail is None:
        return est
    if est["total"] * local <= avail:
        return est
    t, task = cfg.get("trainer") or {}, cfg.get("task") or {}
    drivers = (f"task.duration={task.get('duration')} s at dt={cfg.get('dt')} s (N = {est['N']} steps), "
               f"trainer.batch={t.get('batch')}, trainer.val_batch={t.get('val_batch')}, dtype={cfg.get('dtype')}")
    if est["policy"] > 0.1 * est["total"]:
        drivers += f", policy.hidden={(cfg.get('policy') or {}).get('hidden')}"
    per = f" × {local} processes" if local > 1 else ""
    raise ValueError(f"the run's tasks and trajectories need about {_size(est['total'])}{per} of memory ({drivers}) "
                     f"but {_size(avail)} "
                     f"are available ({where}): shorten task.duration or lower trainer.batch / trainer.val_batch")


# -- resume ---------------------------------------------------------------------------------
def _get(d, path):
    for p in path.split("."):
        if not isinstance(d, dict) or p not in d:
            return False, None
        d = d[p]
    return True, d


def _set(d, path, value, present=True):
    parts = path.split(".")
    for p in parts[:-1]:
        if not isinstance(d.get(p), dict):
            if not present:
                return
            d[p] = {}
        d = d[p]
    if present:
        d[parts[-1]] = copy.deepcopy(value)
    else:
        d.pop(parts[-1], None)


def given_paths(overrides, structure: dict) -> list:
    """The config paths the command-line ``overrides`` set ('' = all of it: a group whose
    option writes to the root, e.g. ``experiment=...``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    paths = []
    for o in OverridesParser.create().parse_overrides(list(overrides)):
        key = o.key_or_group
        if key in structure["packages"] and not o.is_delete():
            option = o.value() if isinstance(o.value(), str) else None
            paths.append(structure["packages"][key].get(option, key))
        else:
            paths.append(key)
    return paths


def _fill(d: dict, src: dict):
    for k, v in src.items():
        if k not in d:
            d[k] = copy.deepcopy(v)
        elif isinstance(v, dict) and isinstance(d[k], dict):
            _fill(d[k], v)


def resume_config(saved: dict, new: dict, overrides, structure: dict, local_rank=None) -> dict:
    """The config a resume runs with: the checkpoint's (``saved``), with the settings given on
    the command line (``overrides``, their values taken from ``new``, the config they
    composed); keys the checkpoint lacks (settings added since) come from ``new``. The saved
    ``trainer.overwrite`` is dropped (a resume replaces nothing; given with it, it is refused). A saved
    ``cuda:N`` becomes this process's ``cuda:local_rank`` under torchrun (the checkpoint
    holds rank 0's)."""
    paths = given_paths(overrides, structure)
    if "" in paths:
        return copy.deepcopy(new)
    eff = copy.deepcopy(saved)
    for path in paths:
        present, value = _get(new, path)
        _set(eff, path, value, present)
    _fill(eff, new)  # settings this checkpoint predates (config_diff lists them)
    if "trainer.overwrite" not in paths and isinstance(eff.get("trainer"), dict):
        # a run started with trainer.overwrite=true (as make train / paper / hil start theirs)
        # replaced what was there then; its resume continues it and replaces nothing
        eff["trainer"]["overwrite"] = False
    dev = eff.get("device")
    if "device" not in paths and local_rank is not None and isinstance(dev, str) and dev.startswith("cuda"):
        eff["device"] = f"cuda:{int(local_rank)}"
    return eff
