"""The kernels compiled ahead of time (``navd build-kernels``, ``navd.estimator.backends.aot``): numba's numbers
bit for bit, under the kernel's own W^X (what systemd's MemoryDenyWriteExecute=yes sets up)
without numba in the process, and never from a build of other sources.

``tests/conftest.py`` builds the module at the session's start when it is missing or stale."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from navd.estimator.backends import compiled
from navd.estimator.backends import aot
from navd.estimator.backends import select as kernels
from navd.config import load_config
from navd.errors import EstimatorError
from navd.replay.inputs import read_can_rows, read_nmea
from navd.replay.run import run_events

REPO = Path(__file__).resolve().parents[1]
RAV4 = REPO.parent / "shared" / "data" / "comma2k19-rav4"
CONFIG = REPO / "config" / "examples" / "toyota-rav4.yaml"
SECONDS = 20.0  # of the RAV4 drive

pytestmark = pytest.mark.skipif(kernels.numba_kernels() is None, reason="numba (navd[fast]) not installed")


@functools.lru_cache(maxsize=None)  # numba's states serve three tests: computed once
def _states(backend: str) -> list[list[float]]:
    """Every output state of the first SECONDS of the RAV4 drive, on ``backend``."""
    cfg = load_config(CONFIG)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, backend=backend))
    frames = read_can_rows(RAV4 / "can.log")
    frames = [r for r in frames if r[0] < frames[0][0] + SECONDS]
    fixes = [f for f in read_nmea(RAV4 / "gnss_ublox.nmea", cfg) if f[0] < frames[-1][0]]
    out: list[list[float]] = []
    run_events(cfg, frames, fixes, None, on_state=lambda st: out.append(
        [v for v in st.values() if isinstance(v, float)]))
    return out


def _same_bits(a: list[list[float]], b: list[list[float]]) -> None:
    assert len(a) == len(b) > 900
    x, y = np.array(a), np.array(b)
    # NaN where NaN, and every other value the very same double
    assert np.array_equal(np.isnan(x), np.isnan(y))
    assert np.array_equal(np.nan_to_num(x, nan=0.0), np.nan_to_num(y, nan=0.0))


def test_the_rav4_drive_on_aot_is_numbas_bit_for_bit():
    """The same filter steps, rewinds for late fixes and GNSS updates as numba's JIT: every
    field of every state identical. (numpy agrees only to rounding, ~1e-12 m.)"""
    aot_states = _states("aot")
    _same_bits(aot_states, _states("numba"))
    numpy_states = np.array(_states("numpy"))
    assert np.nanmax(np.abs(numpy_states - np.array(aot_states))[:, :3]) < 1e-6


MDWE_RUN = r'''
import ctypes, json, sys
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
    print(json.dumps({"no_mdwe": ctypes.get_errno()})); sys.exit(0)
sys.path.insert(0, sys.argv[1])
import test_kernels_aot as T
from navd.estimator.backends.select import get_kernels
name = get_kernels().name
states = T._states("auto")
jit = sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite"))
print(json.dumps({"backend": name, "jit_modules": jit, "states": states}))
'''


@pytest.mark.parametrize("no_numba", ["1", None])
def test_under_wx_memory_navd_runs_on_aot(no_numba):
    """With PR_SET_MDWE (refuse memory that gains exec: the kernel's W^X that systemd's
    MemoryDenyWriteExecute=yes applies) ``auto`` takes the built module and the drive gives
    numba's states to the bit. With ``NAVD_NO_NUMBA=1``, as the unit sets it, numba and
    llvmlite are never imported; with numba allowed, ``import numba`` fails (PermissionError,
    said in a warning) and navd goes on to the same module."""
    env = {k: v for k, v in os.environ.items() if k not in ("NAVD_NO_NUMBA", "NAVD_NO_AOT")}
    if no_numba is not None:
        env["NAVD_NO_NUMBA"] = no_numba
    done = subprocess.run([sys.executable, "-c", MDWE_RUN, str(Path(__file__).parent)], capture_output=True,
                          text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout)
    assert "no_mdwe" not in got, f"this kernel has no PR_SET_MDWE (errno {got.get('no_mdwe')})"
    assert got["backend"] == "aot"
    if no_numba:
        assert got["jit_modules"] == []
    else:
        assert "numba unusable (PermissionError" in done.stderr
    _same_bits(got["states"], _states("numba"))


def test_a_build_of_other_sources_is_refused(monkeypatch, caplog):
    """A module whose stamp is not the sources' (navd updated, the model edited) is never
    loaded: a warning says to build again, ``auto`` goes on to numpy, ``aot`` asked for by name
    is an error that says what to run."""
    real = compiled.source_stamp()
    monkeypatch.setattr(compiled, "source_stamp", lambda: real ^ 1)
    monkeypatch.setattr(compiled, "_AOT_TRIED", False)
    monkeypatch.setattr(compiled, "_AOT", None)
    monkeypatch.setattr(kernels, "_AOT_TRIED", False)
    monkeypatch.setattr(kernels, "_AOT", None)
    monkeypatch.setattr(kernels, "_NUMBA_TRIED", True)
    monkeypatch.setattr(kernels, "_NUMBA", None)  # as with NAVD_NO_NUMBA=1
    with caplog.at_level("WARNING", logger="navd.kernels"):
        assert kernels.get_kernels("auto").name == "numpy"
    assert "built from other sources" in caplog.text and "navd build-kernels" in caplog.text
    with pytest.raises(EstimatorError, match="navd build-kernels"):
        kernels.get_kernels("aot")


def test_no_aot_env_leaves_it_out(monkeypatch):
    monkeypatch.setenv("NAVD_NO_AOT", "1")
    assert compiled.load() is None
    monkeypatch.setenv("NAVD_NO_AOT", "0")
    mod = compiled.load()
    assert mod is not None and mod.source_stamp() == compiled.source_stamp()


def test_build_kernels_command_writes_a_stamped_module(tmp_path):
    """``navd build-kernels --out DIR``: the module and its stamp, the sources' stamp, built
    aside and renamed into place (no build folder left behind); the module's kernels run, and
    it holds the io helpers as well."""
    done = subprocess.run([sys.executable, "-m", "navd", "build-kernels", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "built " in done.stdout
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2 and files[1] == compiled.STAMP_FILE and files[0].startswith(compiled.MODULE_NAME + ".")
    assert int((tmp_path / compiled.STAMP_FILE).read_text(), 16) == compiled.source_stamp()
    probe = ("import sys, numpy as np; sys.path.insert(0, sys.argv[1]); import _kernels_aot as m; "
             "P = np.eye(8) * 2.0; print(m.source_stamp(), m.chol_ok(P), m.chol_ok(-P), "
             "callable(m.pack_frames) and callable(m.scan_candump))")
    run = subprocess.run([sys.executable, "-c", probe, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    stamp, ok, bad, io_helpers = run.stdout.split()
    assert int(stamp) == compiled.source_stamp() and (ok, bad) == ("True", "False")
    assert io_helpers == "True"  # the frame packer and the candump scanner are in it too


def test_every_kernel_is_in_the_table():
    """``aot.ARGS`` names every kernel of the ``Kernels`` namespace (a new kernel must get its
    types there, or the aot backend would lack it)."""
    fields = {f.name for f in dataclasses.fields(kernels.Kernels)} - {"name", "vector"}
    assert set(aot.ARGS) == fields


def test_the_stamp_follows_every_source(tmp_path, monkeypatch):
    """The stamp is the sources' as they are: the same for a copy of them, another as soon as
    one byte of any of them changes."""
    for name in compiled.SOURCES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes((compiled.package_dir() / name).read_bytes())
    real = compiled.source_stamp()
    monkeypatch.setattr(compiled, "package_dir", lambda: tmp_path)
    assert compiled.source_stamp() == real < 1 << 60
    seen = {real}
    for name in compiled.SOURCES:
        text = (tmp_path / name).read_bytes()
        (tmp_path / name).write_bytes(text + b"#")
        seen.add(compiled.source_stamp())
        (tmp_path / name).write_bytes(text)
    assert len(seen) == 1 + len(compiled.SOURCES) and compiled.source_stamp() == real
