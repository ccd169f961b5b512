"""The kernel cache (`device.cbuild`) does not trust a file by its name: a cached library must carry the
build identity (source hash, flags, Python ABI) of what the caller asks for, else it is rebuilt or, when
that is impossible or the loaded module reports another identity, the Python path is used."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from device import cbuild

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                                reason="needs a C compiler")

ROOT = Path(__file__).resolve().parents[1]
SRC_A = "int answer(void) { return 42; }\n"
SRC_B = "int answer(void) { return 7; }\n"


def _answer(path: Path) -> tuple[int, str]:
    lib = ctypes.CDLL(str(path))
    lib.answer.restype = ctypes.c_int
    ident = getattr(lib, cbuild.BUILD_ID_SYMBOL)
    ident.restype = ctypes.c_char_p
    return lib.answer(), ident().decode()


def test_build_id_names_source_flags_and_abi():
    a = cbuild.build_id(SRC_A, ("-O2",))
    assert a == cbuild.build_id(SRC_A, ("-O2",))
    assert a != cbuild.build_id(SRC_B, ("-O2",))
    assert a != cbuild.build_id(SRC_A, ("-O1",))
    assert a.endswith(f"abi={cbuild.python_abi()}")
    assert '"' not in a and "\\" not in a


def test_library_reports_its_identity_and_is_reused(tmp_path):
    path = cbuild.build_library("t", SRC_A, ("-O2",), tmp_path)
    assert _answer(path) == (42, cbuild.build_id(SRC_A, ("-O2",)))
    mtime = path.stat().st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a valid cached file: no rebuild, no warning
        assert cbuild.build_library("t", SRC_A, ("-O2",), tmp_path) == path
    assert path.stat().st_mtime_ns == mtime


@pytest.mark.parametrize("content", ["garbage", "other_build", "truncated"])
def test_wrong_content_under_the_right_name_is_rebuilt(tmp_path, content):
    other = tmp_path / "other"
    expected = cbuild.build_library("t", SRC_A, ("-O2",), tmp_path / "probe")  # only for its name
    target = tmp_path / "cache" / expected.name
    target.parent.mkdir()
    if content == "garbage":
        target.write_bytes(b"\x7fELF not a library")
    elif content == "other_build":  # a valid library of another source (a stale build)
        shutil.copy(cbuild.build_library("t", SRC_B, ("-O2",), other), target)
    else:  # the right build cut short
        target.write_bytes(expected.read_bytes()[:4096])
    with pytest.warns(RuntimeWarning, match="does not carry the build id"):
        path = cbuild.build_library("t", SRC_A, ("-O2",), target.parent)
    assert path == target
    assert _answer(path) == (42, cbuild.build_id(SRC_A, ("-O2",)))


def test_wrong_content_without_a_compiler_is_not_used(tmp_path, monkeypatch):
    good = cbuild.build_library("t", SRC_B, ("-O2",), tmp_path / "b")
    target = tmp_path / "cache" / cbuild.build_library("t", SRC_A, ("-O2",), tmp_path / "a").name
    target.parent.mkdir()
    shutil.copy(good, target)
    monkeypatch.setenv("CC", "false")  # the "compiler" fails
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="does not carry its build id"):
        cbuild.build_library("t", SRC_A, ("-O2",), target.parent)
    assert target.read_bytes() == good.read_bytes()  # left alone, and not handed out


def test_check_build_id():
    cbuild.check_build_id("x", "x", "/c/k.so")
    cbuild.check_build_id(b"x", "x", "/c/k.so")
    for found in ("y", None):
        with pytest.raises(RuntimeError, match=r"not the build this code expects.*delete it"):
            cbuild.check_build_id(found, "x", "/c/k.so")


_PROBE = """
import json, warnings
warnings.simplefilter("always")
from device import rx_kernel, step_kernel
out = {"rx": rx_kernel.unavailable_reason(), "step": step_kernel.unavailable_reason(),
       "step_id": getattr(step_kernel._MOD, "BUILD_ID", None)}
print(json.dumps(out))
"""


def _probe(cache: Path, **env) -> tuple[dict, str]:
    e = {k: v for k, v in os.environ.items() if k not in ("AFO_DEVICE_KERNEL", "CC")}
    e.update(AFO_DEVICE_KERNEL_CACHE=str(cache), **env)
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=e, capture_output=True, text=True,
                          timeout=300, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_device_kernels_swapped_in_the_cache_are_not_used(tmp_path):
    first, _ = _probe(tmp_path)
    assert first["rx"] is None and first["step"] is None
    rx_file, = tmp_path.glob("rx_kernel_*.so")
    step_file, = tmp_path.glob("afo_step_*.so")
    step_good, rx_good = step_file.read_bytes(), rx_file.read_bytes()
    # the step kernel's name holding the receive kernel (valid library, wrong build), the receive kernel's
    # name holding the step kernel: no compiler to rebuild them -> both paths fall back, saying why
    step_file.write_bytes(rx_good)
    rx_file.write_bytes(step_good)
    res, _ = _probe(tmp_path, CC="false")
    assert "does not carry its build id" in res["rx"] and "does not carry its build id" in res["step"]
    assert res["step_id"] is None
    # with a compiler they are rebuilt and report this code's identity
    res, err = _probe(tmp_path)
    assert res["rx"] is None and res["step"] is None, res
    assert err.count("does not carry the build id") == 2, err
    assert res["step_id"] == first["step_id"] and res["step_id"].startswith("src=")
    assert step_file.read_bytes() != rx_good


def test_loaded_module_with_another_identity_is_not_used(tmp_path, monkeypatch):
    """The check after import: a file that passes the cache's look-up but reports another build (here an
    extension / library built from other flags, handed out under the expected name) keeps the Python path."""
    import sysconfig

    from device import rx_kernel, step_kernel

    include = sysconfig.get_paths()["include"]
    other_step = cbuild.build_library(step_kernel.MODULE, step_kernel._EXT,
                                      (*rx_kernel._CFLAGS, f"-I{include}", "-DAFO_OTHER_BUILD"), tmp_path)
    other_rx = cbuild.build_library("rx_kernel", rx_kernel._SOURCE, (*rx_kernel._CFLAGS, "-DAFO_OTHER_BUILD"),
                                    tmp_path)
    for mod, other in ((step_kernel, other_step), (rx_kernel, other_rx)):
        monkeypatch.setattr(mod, "build_library", lambda *a, _p=other, **k: _p)
        monkeypatch.delenv("AFO_DEVICE_KERNEL", raising=False)
        for attr in ("_MOD", "_LIB", "_ERROR"):
            if hasattr(mod, attr):
                monkeypatch.setattr(mod, attr, None)
        assert not mod.available()
        assert "not the build this code expects" in mod.unavailable_reason()
