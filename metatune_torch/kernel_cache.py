"""Where the compiled engine keeps the shared libraries it builds, and how it trusts them.

A cached library is native code this process will ``dlopen``: whoever can write it, or the
directory it is in, runs code in every later training. So the cache lives in a directory
only its user can change, and a library is loaded only if it is the one this user's build
recorded.

**Location** (:func:`cache_dir`), first match:

1. ``$METATUNE_KERNEL_CACHE``: that directory itself;
2. ``$TORCHINDUCTOR_CACHE_DIR/metatune_sweeps`` when ``TORCHINDUCTOR_CACHE_DIR`` names
   anything but inductor's own default (``<tmp>/torchinductor_<user>``, which inductor writes
   back into the environment itself): a cold inductor cache then means cold kernels too,
   as the benchmarks expect;
3. ``$XDG_CACHE_HOME/metatune_torch/sweeps``, ``XDG_CACHE_HOME`` defaulting to ``~/.cache``.

The shared temporary directory is never the default.

**Directory check** (:func:`unsafe_reason`): the directory must be owned by the user and
not group/world-writable, and every directory above it owned by the user or root and not
writable by others unless sticky (``/tmp``): otherwise another user could swap the
directory or its files between the check and the load. A missing directory is created
with mode 0700. One that fails is not used: a warning names it and why, and this
process builds into a fresh private directory (``mkdtemp``, removed at exit) instead.

**Library check** (:func:`load_library`): each ``<key>.so`` is built by g++ in a private
temporary directory beside it, and its SHA-256 is written by the same build to
``<key>.sha256`` (``sha256sum`` format), both moved into place with ``os.replace``
(atomic: a parallel process sees all or nothing). Before a load, both files must be regular
files owned by the user, not group/world-writable, and the library's digest must equal
the recorded one; on any mismatch (a planted or altered library, a digest file missing
or foreign) it is rebuilt, and a library whose digest does not match is never loaded.
"""
from __future__ import annotations

import atexit
import hashlib
import logging
import os
import shutil
import stat
import subprocess
import tempfile

log = logging.getLogger(__name__)

ENV = "METATUNE_KERNEL_CACHE"
_fallback = None   # this process's private directory, for when the configured one is unsafe
_warned = set()


def configured_dir() -> str:
    """The cache directory the environment asks for (module docstring), not yet checked."""
    own = os.environ.get(ENV)
    if own:
        return os.path.abspath(os.path.expanduser(own))
    inductor = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if inductor and os.path.abspath(inductor) != os.path.abspath(_inductor_default()):
        return os.path.join(os.path.abspath(inductor), "metatune_sweeps")
    return os.path.join(user_cache_root(), "sweeps")


def user_cache_root() -> str:
    """``$XDG_CACHE_HOME/metatune_torch`` (``~/.cache/metatune_torch``): this user's own."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = xdg if os.path.isabs(xdg) else os.path.join(os.path.expanduser("~"), ".cache")  # XDG: relative = unset
    return os.path.join(base, "metatune_torch")


def compiler() -> str:
    """The C++ compiler every kernel of this package is built with: ``$CXX``, else the one
    inductor is configured with, else ``g++`` (whether it is on PATH is the caller's check)."""
    import torch._inductor.config as inductor
    return os.environ.get("CXX") or inductor.cpp.cxx[-1] or "g++"


def _inductor_default() -> str:
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    return default_cache_dir()


def unsafe_reason(path: str):
    """Why ``path`` (an existing directory) could be changed by someone other than this
    user, or None if it cannot: it must be owned by the user and not group/world-writable,
    every directory above it owned by the user or root and not writable by others unless
    sticky. Symbolic links are resolved first and the real path is what is checked."""
    if not hasattr(os, "geteuid"):  # no POSIX ownership to check (not a platform the kernels build on)
        return None
    me = os.geteuid()
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if not stat.S_ISDIR(st.st_mode):
        return "is not a directory"
    if st.st_uid != me:
        return f"is owned by uid {st.st_uid}, not by this user (uid {me})"
    if st.st_mode & 0o022:
        return f"is writable by others (mode {stat.S_IMODE(st.st_mode):04o})"
    parent = os.path.dirname(real)
    while True:
        st = os.stat(parent)
        if st.st_uid not in (me, 0):
            return f"lies in {parent}, owned by uid {st.st_uid}"
        if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
            return f"lies in {parent}, writable by others (mode {stat.S_IMODE(st.st_mode):04o}, not sticky)"
        up = os.path.dirname(parent)
        if up == parent:
            return None
        parent = up


def private_dir(path: str) -> str:
    """``path``, created (mode 0700) if missing, if :func:`unsafe_reason` passes it; else,
    with a warning naming it, this process's fresh private directory."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        why = unsafe_reason(path)
    except OSError as e:
        why = f"cannot be created ({e.strerror})"
    if why is None:
        return os.path.realpath(path)
    if path not in _warned:
        _warned.add(path)
        log.warning("compiled-kernel cache %s %s: not used; building into a private temporary directory for "
                    "this run instead (set %s to a directory only you can write, mode 0700)", path, why, ENV)
    return fallback_dir()


def fallback_dir() -> str:
    """A directory of this process only (``mkdtemp``: mode 0700), removed when it exits."""
    global _fallback
    if _fallback is None:
        _fallback = tempfile.mkdtemp(prefix="metatune_kernels_")
        atexit.register(shutil.rmtree, _fallback, True)
    return _fallback


def cache_dir() -> str:
    """The checked directory the sweep kernels are cached in (module docstring)."""
    return private_dir(configured_dir())


# ---- one library: built once, its digest recorded, checked before every load -------------------

def _own_file_digest(path: str):
    """SHA-256 (hex) of ``path`` if it is a regular file (not a link) owned by this user and
    not group/world-writable, else None. Read through one descriptor, so the checks and the
    digest are of the same file."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_mode & 0o022 or (
                hasattr(os, "geteuid") and st.st_uid != os.geteuid()):
            return None
        h = hashlib.sha256()
        with os.fdopen(fd, "rb", closefd=False) as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()
    finally:
        os.close(fd)


def recorded_digest(folder: str, key: str):
    """The SHA-256 the build of ``<key>.so`` recorded in ``<key>.sha256`` (a trusted file:
    :func:`_own_file_digest`'s checks), or None."""
    path = os.path.join(folder, f"{key}.sha256")
    if _own_file_digest(path) is None:
        return None
    try:
        with open(path) as f:
            parts = f.read().split()
    except OSError:
        return None
    if len(parts) != 2 or parts[1] != f"{key}.so" or len(parts[0]) != 64 or set(parts[0]) - set("0123456789abcdef"):
        return None
    return parts[0]


def verified(folder: str, key: str) -> bool:
    """Whether ``<key>.so`` in ``folder`` is the library this user's build recorded."""
    want = recorded_digest(folder, key)
    return want is not None and _own_file_digest(os.path.join(folder, f"{key}.so")) == want


def build_and_load(folder: str, key: str, source: str, cxx: str, flags, headers=None):
    """Compile ``source`` with ``cxx flags``, load it, and cache it as ``<key>.so`` in
    ``folder`` with its digest in ``<key>.sha256``: both written in a private temporary
    directory there and moved into place with ``os.replace`` (atomic; the library first, so
    a reader in between sees a mismatch and builds too, never a wrong library passing).
    What is loaded is the file this call compiled, before anyone else could touch it.
    ``headers``: ``{file name: text}`` written beside the source (the files it includes)."""
    import ctypes

    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        cpp, so = os.path.join(tmp, "kernel.cpp"), os.path.join(tmp, "kernel.so")
        for name, text in (headers or {}).items():
            if os.path.basename(name) != name:
                raise ValueError(f"a header name must be a plain file name, got {name!r}")
            with open(os.path.join(tmp, name), "w") as f:
                f.write(text)
        with open(cpp, "w") as f:
            f.write(source)
        res = subprocess.run([cxx, *flags, cpp, "-o", so], capture_output=True, text=True)
        if res.returncode:
            raise RuntimeError(f"C++ compile of a kernel failed: {res.stderr[-2000:]}")
        os.chmod(so, 0o700)
        digest = _own_file_digest(so)
        lib = ctypes.CDLL(so)
        rec = os.path.join(tmp, "kernel.sha256")
        with open(rec, "w") as f:
            f.write(f"{digest}  {key}.so\n")
        os.chmod(rec, 0o600)
        os.replace(so, os.path.join(folder, f"{key}.so"))
        os.replace(rec, os.path.join(folder, f"{key}.sha256"))
    log.debug("built compiled kernel %s", os.path.join(folder, f"{key}.so"))
    return lib


def load_library(key: str, source: str, cxx: str, flags, folder: str = None, headers=None):
    """The ``ctypes.CDLL`` of ``source`` compiled with ``cxx flags``, cached as ``<key>.so``
    in ``folder`` (default :func:`cache_dir`; checked with :func:`private_dir`): loaded if
    :func:`verified`, else rebuilt (:func:`build_and_load`; ``headers`` as there). ``key``
    must identify source, headers, compiler, flags and machine (the caller's hash)."""
    import ctypes

    folder = cache_dir() if folder is None else private_dir(folder)
    so = os.path.join(folder, f"{key}.so")
    if verified(folder, key):
        return ctypes.CDLL(so)
    if os.path.lexists(so):
        log.warning("compiled kernel %s does not match the digest its build recorded: not loaded, rebuilt", so)
    return build_and_load(folder, key, source, cxx, flags, headers)
