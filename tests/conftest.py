"""Shared fixtures and the rule for real-part tests.

Markers (declared in pyproject.toml): ``uml`` (User-Mode Linux: real SocketCAN / systemd),
``gpsd`` (gpsd + gpsfake), ``slow``.

Outside CI a ``uml``/``gpsd`` test whose part is missing here is skipped with the reason. In CI
(``CI`` set to true/1/yes) it must not skip: a missing part fails the test, and any such test
that would end as skipped (for any reason) is reported failed instead.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
# the harness package lives in tests/; make it importable whatever pytest's import mode
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

from harness import gpsd as _gpsd  # noqa: E402
from harness import uml as _uml  # noqa: E402

REAL_PART_MARKERS = ("uml", "gpsd", "shared_data")
#: the real drive that nobody here recorded (``shared_data`` marker and fixture)
RAV4_DATA = REPO.parent / "shared" / "data" / "comma2k19-rav4"


def pytest_sessionstart(session: pytest.Session) -> None:
    """The estimator's kernels compiled ahead of time (``navd build-kernels``) are built, when
    missing or stale and numba is installed, before any test module is collected: the ``aot``
    backend is tested beside numba and numpy, and it is what the systemd unit runs in UML."""
    import importlib.util

    from navd.estimator.backends import compiled

    if importlib.util.find_spec("numba") is not None and compiled.load() is None:
        from navd.commands.build_kernels import build
        from navd.errors import EstimatorError

        print(f"\nbuilding {compiled.MODULE} (navd build-kernels) ...", flush=True)
        try:
            build()  # the estimator's kernels and the io helpers, as the command builds them
        except EstimatorError as exc:  # the tests of the aot backend fail, saying why
            print(f"could not build {compiled.MODULE}: {exc}", flush=True)


def in_ci() -> bool:
    """True when running under CI (``CI=true``): real-part tests may not skip there."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes", "on")


def _unavailable(marker: str) -> str | None:
    if marker == "uml":
        return _uml.uml_unavailable_reason()
    if marker == "gpsd":
        return _gpsd.gpsfake_unavailable_reason()
    if marker == "shared_data":
        missing = [n for n in ("can.log", "gnss_ublox.nmea") if not (RAV4_DATA / n).is_file()]
        return f"shared data missing: {', '.join(str(RAV4_DATA / n) for n in missing)}" if missing else None
    return None


def need_or_skip(reason: str) -> None:
    """Skip with ``reason`` outside CI; fail with it in CI."""
    if in_ci():
        pytest.fail(f"CI must run this real-part test, but: {reason}", pytrace=False)
    pytest.skip(reason)


def pytest_runtest_setup(item: pytest.Item) -> None:
    for marker in REAL_PART_MARKERS:
        if item.get_closest_marker(marker) is not None:
            reason = _unavailable(marker)
            if reason:
                need_or_skip(reason)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report = outcome.get_result()
    if not in_ci() or not report.skipped or hasattr(report, "wasxfail"):
        return  # an expected failure (xfail) is reported as skipped too: leave it
    if any(item.get_closest_marker(m) for m in REAL_PART_MARKERS):
        # a skip from inside the test, a skipif mark or a fixture: CI must not accept it
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"real-part test skipped in CI (not allowed): {reason}"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository's root folder."""
    return REPO


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``<repo>/../shared/data/comma2k19-rav4``: skipped when absent, except in CI (fails)."""
    path = RAV4_DATA
    if not path.is_dir():
        reason = f"shared data not found at {path}"
        if in_ci():
            pytest.fail(f"CI needs the shared data: {reason}", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def uml():
    """:func:`harness.uml.run_in_uml`, after checking UML can boot here (skip outside CI, fail
    in CI)."""
    reason = _uml.uml_unavailable_reason()
    if reason:
        need_or_skip(reason)
    return _uml.run_in_uml


@pytest.fixture(scope="session")
def uml_navd(uml, tmp_path_factory):
    """:func:`harness.uml.run_in_uml` for boots that start ``navd run``: every boot shares one
    numba cache (a host folder mounted writable, ``NUMBA_CACHE_DIR``), filled once per session
    by :func:`harness.uml.warm_numba_cache`, so navd loads its kernels in seconds instead of
    compiling them in every boot."""
    cache = tmp_path_factory.mktemp("uml-numba-cache")
    _uml.warm_numba_cache(cache, outdir=tmp_path_factory.mktemp("uml-numba-warm"))

    def run(script: str, *, env: dict[str, str] | None = None,
            writable: tuple[Path, ...] = (), **kw):
        return uml(script, **_uml.with_numba_cache(cache, env, writable), **kw)

    return run


@pytest.fixture(scope="session")
def gpsfake():
    """:class:`harness.gpsd.GpsFake`, after checking gpsd and gpsfake are here (skip outside
    CI, fail in CI)."""
    reason = _gpsd.gpsfake_unavailable_reason()
    if reason:
        need_or_skip(reason)
    return _gpsd.GpsFake
