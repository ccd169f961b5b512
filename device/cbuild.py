"""Build-once cache for the project's small C kernels (device receive kernel, HIL EFM and plant kernels).

A kernel is one C source string compiled with the system C compiler (``$CC``, else ``cc`` / ``gcc``) into a
shared library named ``{name}_{tag}.so``, where tag is a hash of its build identity (`build_id`: the
source's sha256, the flags and the running interpreter's ABI), so a changed kernel is rebuilt and an
unchanged one is loaded from the cache. No new Python dependency; callers load the result (ctypes or as an
extension module) and fall back to their pure-Python reference path when this raises.

The file name alone is not trusted: every library carries its build identity (`BUILD_ID_SYMBOL`, a
function returning the string, and the string itself behind `BUILD_ID_MARK` in its read-only data).
`build_library` reads a cached file before handing it out and rebuilds it when the identity is not in it
(a stale build, another kernel copied over it, a truncated or altered file); after loading, callers
compare what the library reports with `build_id` (`check_build_id`) and use their Python path on a
mismatch. This guards against stale and damaged caches, not against someone who can write the cache
folder on purpose.
"""

from __future__ import annotations

import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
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


#: the exported C function every built library carries: ``const char *afo_build_id(void)``
BUILD_ID_SYMBOL = "afo_build_id"
#: the bytes in front of the identity string in the library's read-only data (what `build_library` looks for)
BUILD_ID_MARK = b"AFO-BUILD-ID:"


def python_abi() -> str:
    """The running interpreter's extension ABI (``SOABI``, e.g. ``cpython-311-x86_64-linux-gnu``)."""
    return sysconfig.get_config_var("SOABI") or f"{sys.implementation.cache_tag}-{sys.platform}"


def build_id(source: str, cflags: Sequence[str]) -> str:
    """The identity a library built from `source` with `cflags` by this interpreter carries: the source's
    sha256, the flags' sha256 (first 16 hex digits) and `python_abi()`. ASCII, no quotes or backslashes."""
    src = hashlib.sha256(source.encode()).hexdigest()
    flags = hashlib.sha256("\0".join(cflags).encode()).hexdigest()[:16]
    return f"src={src} flags={flags} abi={python_abi()}"


def _stamp(ident: str) -> str:
    """C text appended to a kernel's source: the identity string (marked, kept by the linker) and the
    function returning it."""
    mark = BUILD_ID_MARK.decode()
    return (f"\n/* appended by device.cbuild */\n"
            f'__attribute__((used, visibility("default"))) const char afo_build_id_text[] = "{mark}{ident}";\n'
            f'__attribute__((visibility("default"))) const char *{BUILD_ID_SYMBOL}(void) '
            f"{{ return afo_build_id_text + {len(mark)}; }}\n")


def _carries(path: Path, ident: str) -> bool:
    """Whether the file at `path` holds the marked identity `ident` (NUL-terminated)."""
    try:
        return BUILD_ID_MARK + ident.encode() + b"\0" in path.read_bytes()
    except OSError:
        return False


def check_build_id(found: object, expected: str, path: Path | str) -> None:
    """Raise RuntimeError (with what to do) unless the identity a loaded library reported (`found`: str,
    bytes or None when it has none) is `expected`."""
    if isinstance(found, bytes):
        found = found.decode(errors="replace")
    if found != expected:
        raise RuntimeError(
            f"{path} is not the build this code expects (it reports {found!r}, expected {expected!r}): a stale "
            f"or altered cache file; delete it (or its folder {Path(path).parent}) to have it rebuilt at the "
            f"next start; the Python path is used meanwhile")


def build_library(name: str, source: str, cflags: Sequence[str], cache: Path) -> Path:
    """Path of the shared library built from `source` with `cflags`, compiling it into `cache` first if it
    is not there yet or if the cached file does not carry `build_id(source, cflags)` (then rebuilt, with a
    RuntimeWarning saying so). The build happens in a temporary folder and is moved in atomically, so
    concurrent builders never load a partial file. Raises RuntimeError (no compiler), OSError or
    subprocess.SubprocessError (the compiler failed; its stderr is on the exception)."""
    ident = build_id(source, cflags)
    tag = hashlib.sha256(ident.encode()).hexdigest()[:16]
    cache.mkdir(parents=True, exist_ok=True)
    lib_path = cache / f"{name}_{tag}.so"
    stale = lib_path.exists()
    if stale and _carries(lib_path, ident):
        return lib_path
    compiler = shlex.split(os.environ.get("CC", "")) or [c for c in (shutil.which("cc") or shutil.which("gcc"),) if c]
    if not compiler:
        why = f"{lib_path} does not carry its build id and cannot be rebuilt: " if stale else ""
        raise RuntimeError(f"{why}no C compiler (cc/gcc) on PATH")
    if stale:
        warnings.warn(f"{lib_path} does not carry the build id {ident!r} (a stale or altered cache file): "
                      f"rebuilding it", RuntimeWarning, stacklevel=2)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src = Path(tmp) / f"{name}.c"
        src.write_text(source + _stamp(ident))
        tmp_lib = Path(tmp) / lib_path.name
        try:
            subprocess.run([*compiler, *cflags, "-shared", "-fPIC", "-o", str(tmp_lib), str(src), "-lm"],
                           check=True, capture_output=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as exc:
            if stale:  # say why a build was attempted at all
                raise RuntimeError(f"rebuilding {lib_path} (it does not carry its build id) failed: "
                                   f"{build_error(exc)}") from exc
            raise
        if not _carries(tmp_lib, ident):
            raise RuntimeError(f"the compiler's output for {name} does not hold its build id (a linker that "
                               f"drops unused data?): check $CC / the flags {list(cflags)}")
        os.replace(tmp_lib, lib_path)
    return lib_path


def build_error(exc: BaseException) -> str:
    """One-line reason a build / load failed: the exception and the start of the compiler's stderr."""
    detail = getattr(exc, "stderr", b"") or b""
    if isinstance(detail, bytes):
        detail = detail.decode(errors="replace")
    return f"{exc} {detail[:500]}".strip()
