"""Issue 24, item 15: the compiled engine's cached libraries are native code loaded from
disk, so a library is loaded only from a directory no other user can write and only if it
matches the digest its build recorded (``metatune_torch.kernel_cache``).

A planted library here has a constructor that writes a marker file: if it were ever
``dlopen``-ed the marker would exist (the control test shows that it does when the library
is loaded directly). Each load runs in a fresh Python process, since a process that has
already loaded a path gets the same handle back from ``dlopen`` without reading the file.
The last test drives the attack through ``train.py trainer.path=compiled``."""
from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CXX = os.environ.get("CXX", "g++")
needs_gxx = pytest.mark.skipif(shutil.which(CXX) is None, reason="needs g++ to build the test libraries")
AVX512 = torch.backends.cpu.get_cpu_capability() == "AVX512"

KEY = "0123456789abcdef0123456789abcdef"
FLAGS = ["-O1", "-shared", "-fPIC", "-w"]
HONEST = 'extern "C" int answer() { return 42; }\n'
PLANTED = """#include <stdio.h>
__attribute__((constructor)) static void planted() {{
  FILE* f = fopen("{marker}", "w");
  if (f) {{ fputs("planted code ran", f); fclose(f); }}
}}
extern "C" int answer() {{ return 666; }}
"""
# load_library in a fresh process, the cache dir from METATUNE_KERNEL_CACHE (as a user sets it)
LOADER = """import logging, sys
logging.basicConfig(level=logging.DEBUG, format="%(levelname)s %(name)s: %(message)s")
from metatune_torch.kernel_cache import load_library
lib = load_library(sys.argv[1], open(sys.argv[2]).read(), sys.argv[3], sys.argv[4:])
print("ANSWER", lib.answer())
"""


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("METATUNE_KERNEL_CACHE", "TORCHINDUCTOR_CACHE_DIR")}
    env.update(extra)
    return env


def load_in_child(tmp_path, cache, source=HONEST):
    """``(answer, log)`` of ``load_library(KEY, source)`` in a fresh process, cache ``cache``."""
    src = tmp_path / "honest.cpp"
    src.write_text(source)
    r = subprocess.run([sys.executable, "-c", LOADER, KEY, str(src), CXX, *FLAGS], cwd=ROOT, capture_output=True,
                       text=True, timeout=120, env=_env(METATUNE_KERNEL_CACHE=str(cache), XDG_CACHE_HOME=str(tmp_path)))
    assert r.returncode == 0, r.stderr[-3000:]
    answers = [line.split()[1] for line in r.stdout.splitlines() if line.startswith("ANSWER")]
    return int(answers[0]), r.stderr


def build_planted(tmp_path, marker):
    """The planted library (its constructor writes ``marker``), built with g++."""
    src, so = tmp_path / "planted.cpp", tmp_path / "planted.so"
    src.write_text(PLANTED.format(marker=marker))
    subprocess.run([CXX, *FLAGS, str(src), "-o", str(so)], check=True, capture_output=True, timeout=120)
    return so


def sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def private(path):
    path.mkdir(mode=0o700)
    os.chmod(path, 0o700)  # whatever the umask
    return path


@needs_gxx
def test_the_planted_library_runs_its_code_when_loaded_directly(tmp_path):
    """The control: the marker mechanism works, so its absence below means 'never loaded'."""
    marker = tmp_path / "marker"
    so = build_planted(tmp_path, marker)
    r = subprocess.run([sys.executable, "-c", f"import ctypes; print(ctypes.CDLL({str(so)!r}).answer())"],
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "666" and marker.read_text() == "planted code ran"


@needs_gxx
def test_the_honest_library_is_built_recorded_and_then_loaded_from_the_cache(tmp_path):
    cache = private(tmp_path / "cache")
    answer, log = load_in_child(tmp_path, cache)
    assert answer == 42 and "built compiled kernel" in log
    so, rec = cache / f"{KEY}.so", cache / f"{KEY}.sha256"
    assert rec.read_text() == f"{sha256(so)}  {KEY}.so\n"  # sha256sum -c format
    for f in (so, rec):
        assert stat.S_IMODE(f.stat().st_mode) & 0o077 == 0 and f.stat().st_uid == os.geteuid()
    mtime = so.stat().st_mtime_ns
    answer, log = load_in_child(tmp_path, cache)
    assert answer == 42 and "built compiled kernel" not in log and so.stat().st_mtime_ns == mtime  # not rebuilt


@needs_gxx
@pytest.mark.parametrize("how", ["wrong digest", "no digest file", "digest file writable by others",
                                 "library writable by others", "a link to the library"])
def test_a_planted_library_is_never_loaded_and_is_rebuilt(tmp_path, how):
    cache = private(tmp_path / "cache")
    assert load_in_child(tmp_path, cache)[0] == 42  # the honest build, recorded
    marker = tmp_path / "marker"
    planted = build_planted(tmp_path, marker)
    so, rec = cache / f"{KEY}.so", cache / f"{KEY}.sha256"
    if how == "a link to the library":
        so.unlink()
        so.symlink_to(planted)
        rec.write_text(f"{sha256(planted)}  {KEY}.so\n")
    else:
        shutil.copyfile(planted, so)
        if how == "no digest file":
            rec.unlink()
        elif how != "wrong digest":  # the digest matches, but someone else could have written either file
            rec.write_text(f"{sha256(so)}  {KEY}.so\n")
            os.chmod(rec if how == "digest file writable by others" else so, 0o666)
    answer, log = load_in_child(tmp_path, cache)
    assert not marker.exists(), "the planted library was loaded"
    assert answer == 42 and "does not match the digest its build recorded" in log and "built compiled kernel" in log
    assert not so.is_symlink() and rec.read_text() == f"{sha256(so)}  {KEY}.so\n"  # the rebuilt one, recorded


@needs_gxx
@pytest.mark.parametrize("how", ["mode 0777", "inside a directory others can write", "owned by another user"])
def test_a_cache_dir_others_could_write_is_not_used(tmp_path, how):
    """A library and a matching digest are planted in a directory another user could have
    written: neither is trusted, the kernel is built in a private directory instead."""
    if how == "owned by another user" and os.geteuid() != 0:
        pytest.skip("making a directory owned by another user needs root")
    if how == "inside a directory others can write":
        shared = tmp_path / "shared"
        shared.mkdir()
        os.chmod(shared, 0o777)  # not sticky: anyone may rename the private directory inside
        cache = private(shared / "cache")
    else:
        cache = private(tmp_path / "cache")
    marker = tmp_path / "marker"
    so = cache / f"{KEY}.so"
    shutil.copyfile(build_planted(tmp_path, marker), so)
    os.chmod(so, 0o700)
    (cache / f"{KEY}.sha256").write_text(f"{sha256(so)}  {KEY}.so\n")
    if how == "mode 0777":
        os.chmod(cache, 0o777)
    elif how == "owned by another user":
        for p in (cache, so, cache / f"{KEY}.sha256"):
            os.chown(p, 65534, 65534)
    before = sorted(os.listdir(cache))
    answer, log = load_in_child(tmp_path, cache)
    assert not marker.exists(), "the planted library was loaded"
    assert answer == 42 and f"compiled-kernel cache {cache}" in log and "not used" in log
    assert sorted(os.listdir(cache)) == before  # nothing built into (or taken from) it


def test_the_cache_location_is_per_user_and_overridable(tmp_path, monkeypatch):
    from metatune_torch import kernel_cache as kc
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.delenv(kc.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # inductor sets this itself
    assert kc.configured_dir() == str(tmp_path / "xdg" / "metatune_torch" / "sweeps")
    d = kc.cache_dir()
    assert d == str(tmp_path / "xdg" / "metatune_torch" / "sweeps") and stat.S_IMODE(os.stat(d).st_mode) == 0o700
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # XDG: a relative path counts as unset
    assert kc.configured_dir() == os.path.join(os.path.expanduser("~"), ".cache", "metatune_torch", "sweeps")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "ind"))  # a user's: cold inductor = cold kernels
    assert kc.configured_dir() == str(tmp_path / "ind" / "metatune_sweeps")
    monkeypatch.setenv(kc.ENV, str(tmp_path / "mine"))
    assert kc.configured_dir() == str(tmp_path / "mine")


@pytest.mark.skipif(not AVX512, reason="the C++ sweep kernels need AVX-512 (elsewhere the engine uses inductor)")
@pytest.mark.skipif(shutil.which(CXX) is None, reason="needs g++")
def test_sweep_kernels_are_recorded_and_give_the_eager_numbers(tmp_path, monkeypatch):
    from conftest import make_inputs
    from metatune_torch.closed_loop import ClosedLoop
    from metatune_torch.engines import make_engine
    from metatune_torch.gains import default_gains

    monkeypatch.setenv("METATUNE_KERNEL_CACHE", str(tmp_path / "k"))
    loop = ClosedLoop.default()
    x0, xh0, ref, dist, noise = make_inputs(B=3, N=8)
    gains = default_gains(3, 1).expand(3, 8, 18)
    eager = make_engine(loop, "eager").steps(x0, xh0, ref, dist, noise[:, 1:], gains)
    comp = make_engine(loop, "compiled").steps(x0, xh0, ref, dist, noise[:, 1:], gains)
    for a, e in zip(comp, eager):
        assert torch.allclose(a, e, rtol=1e-12, atol=1e-12)
    libs = sorted(p for p in os.listdir(tmp_path / "k") if p.endswith(".so"))
    assert libs and all(sha256(tmp_path / "k" / p) == (tmp_path / "k" / (p[:-3] + ".sha256")).read_text().split()[0]
                        for p in libs)


def test_an_inductor_cache_others_could_write_is_replaced_before_compiling(tmp_path, monkeypatch, caplog):
    """Inductor loads what its cache holds unchecked: where the sweep kernels cannot be
    written the engine compiles with inductor, and first moves it off a directory another
    user could write, to ``<user cache>/inductor`` (mode 0700)."""
    import logging
    from metatune_torch.compiled import _private_inductor_cache

    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(shared))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    with caplog.at_level(logging.WARNING, logger="metatune_torch"):
        _private_inductor_cache()
    safe = tmp_path / "xdg" / "metatune_torch" / "inductor"
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(safe) and stat.S_IMODE(safe.stat().st_mode) == 0o700
    assert f"inductor's cache {shared} is writable by others" in caplog.text
    caplog.clear()
    _private_inductor_cache()  # a private one is kept
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(safe) and not caplog.text


TINY = ["mode=adj_fixed", "dtype=float64", "task.duration=0.1", "task.kinds=[circle_2d]", "trainer.batch=2",
        "trainer.val_batch=2", "trainer.steps=1", "trainer.val_every=1", "trainer.checkpoint_every=1",
        "trainer.progress=false", "logger=none", "trainer.overwrite=true"]


def train(run, env, path="compiled"):
    r = subprocess.run([sys.executable, "train.py", *TINY, f"trainer.path={path}", f"hydra.run.dir={run}"], cwd=ROOT,
                       capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout + r.stderr, torch.load(os.path.join(run, "artefact.pt"), weights_only=True)["gains"]


@pytest.mark.skipif(not AVX512, reason="the sweep kernels need AVX-512: elsewhere train.py never reads their cache")
@needs_gxx
def test_train_py_does_not_load_sweep_kernels_planted_in_its_cache(tmp_path):
    """A compiled training fills its kernel cache (METATUNE_KERNEL_CACHE); every library in it
    is then replaced by the planted one, the digest files left as the build wrote them. The
    next training loads none of them (no marker), rebuilds them, and tunes the same gains
    as the first and, up to round-off, as the eager engine."""
    kern = private(tmp_path / "kernels")
    env = _env(METATUNE_KERNEL_CACHE=str(kern), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    _, first = train(tmp_path / "run1", env)
    libs = sorted(kern.glob("*.so"))
    assert libs, "the first training cached no sweep kernel"
    marker = tmp_path / "marker"
    planted = build_planted(tmp_path, marker)
    for lib in libs:
        shutil.copyfile(planted, lib)
    out, second = train(tmp_path / "run2", env)
    assert not marker.exists(), "a planted library was loaded during training"
    assert out.count("does not match the digest its build recorded") == len(libs)
    assert all(sha256(lib) != sha256(planted) for lib in libs)  # rebuilt
    assert torch.equal(first, second)
    _, eager = train(tmp_path / "run3", env, path="eager")
    assert torch.allclose(first, eager, rtol=1e-9, atol=1e-12), (first, eager)


@needs_gxx
def test_train_py_compiles_nothing_into_a_cache_dir_others_can_write(tmp_path):
    """``train.py trainer.path=compiled`` with both caches pointed at directories open to
    everyone, a planted library in each: it trains, warns, and neither writes to those
    directories nor loads what is in them."""
    ind, kern = tmp_path / "inductor", tmp_path / "kernels"
    marker = tmp_path / "marker"
    planted = build_planted(tmp_path, marker)
    for d in (ind, kern):
        d.mkdir()
        shutil.copyfile(planted, d / f"{KEY}.so")
        (d / f"{KEY}.sha256").write_text(f"{sha256(planted)}  {KEY}.so\n")
        os.chmod(d, 0o777)
    before = {d: sorted(os.listdir(d)) for d in (ind, kern)}
    # the inductor graphs go to the user's own cache (<user cache>/inductor): warm after a first run
    env = _env(TORCHINDUCTOR_CACHE_DIR=str(ind), METATUNE_KERNEL_CACHE=str(kern))
    out, gains = train(tmp_path / "run", env)
    assert not marker.exists(), "a planted library was loaded during training"
    assert {d: sorted(os.listdir(d)) for d in (ind, kern)} == before
    assert f"compiled-kernel cache {kern} is writable by others" in out if AVX512 else \
        f"inductor's cache {ind} is writable by others" in out
    assert torch.isfinite(gains).all()
