"""Build-once cache for the project's small C kernels (device receive kernel, HIL EFM and plant kernels).

A kernel is one C source string compiled with the system C compiler (``$CC``, else ``cc`` / ``gcc``) into a
shared library named ``{name}_{tag}.so``, where tag is a hash of the source and the flags, so a changed
kernel is rebuilt and an unchanged one is loaded from the cache. No new Python dependency; callers load the
result with ctypes and fall back to their pure-Python reference path when this raises.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path


def cache_dir(env_var: str, leaf: str) -> Path:
    """The folder for built kernels: ``$env_var`` if set, else ``$XDG_CACHE_HOME`` (or ``~/.cache``)
    ``/afo-controller/<leaf>``."""
    env = os.environ.get(env_var)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "afo-controller" / leaf


def build_library(name: str, source: str, cflags: Sequence[str], cache: Path) -> Path:
    """Path of the shared library built from `source` with `cflags`, compiling it into `cache` first if it
    is not there yet. The build happens in a temporary folder and is moved in atomically, so concurrent
    builders never load a partial file. Raises RuntimeError (no compiler), OSError or
    subprocess.SubprocessError (the compiler failed; its stderr is on the exception)."""
    tag = hashlib.sha256((source + " ".join(cflags)).encode()).hexdigest()[:16]
    cache.mkdir(parents=True, exist_ok=True)
    lib_path = cache / f"{name}_{tag}.so"
    if lib_path.is_file():
        return lib_path
    compiler = shlex.split(os.environ.get("CC", "")) or [c for c in (shutil.which("cc") or shutil.which("gcc"),) if c]
    if not compiler:
        raise RuntimeError("no C compiler (cc/gcc) on PATH")
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_text(source)
        tmp_lib = Path(tmp) / lib_path.name
        subprocess.run([*compiler, *cflags, "-shared", "-fPIC", "-o", str(tmp_lib), str(src), "-lm"],
                       check=True, capture_output=True, timeout=120)
        os.replace(tmp_lib, lib_path)
    return lib_path


def build_error(exc: BaseException) -> str:
    """One-line reason a build / load failed: the exception and the start of the compiler's stderr."""
    detail = getattr(exc, "stderr", b"") or b""
    if isinstance(detail, bytes):
        detail = detail.decode(errors="replace")
    return f"{exc} {detail[:500]}".strip()
