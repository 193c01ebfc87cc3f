"""The CI rule of tests/conftest.py, checked by running pytest on a throwaway suite: in CI a
``uml``/``gpsd`` test that would skip fails; outside CI it skips; other tests skip as usual."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path


TESTS = Path(__file__).resolve().parent

SUITE_CONFTEST = f'''
import importlib.util
spec = importlib.util.spec_from_file_location("navd_tests_conftest", {str(TESTS / "conftest.py")!r})
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
globals().update({{k: getattr(mod, k) for k in dir(mod)
                  if k.startswith("pytest_") or k in ("uml", "gpsfake", "repo_root")}})

def pytest_configure(config):
    for m in ("uml", "gpsd", "slow"):
        config.addinivalue_line("markers", m + ": test marker")
'''

SUITE_TESTS = '''
import pytest

@pytest.mark.uml
def test_uml_skips_itself():
    pytest.skip("pretend the kernel is missing")

@pytest.mark.gpsd
def test_gpsd_part_missing(gpsfake):
    pass

def test_plain_skip():
    pytest.skip("not a real-part test")

@pytest.mark.uml
def test_uml_passes():
    assert True
'''


def run_suite(tmp_path: Path, ci: str | None) -> dict[str, int]:
    (tmp_path / "conftest.py").write_text(SUITE_CONFTEST)
    (tmp_path / "test_suite.py").write_text(SUITE_TESTS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    # no gpsfake on this PATH: the gpsd part is "missing" (gpsd itself is found in /usr/sbin)
    env["PATH"] = str(Path(sys.executable).parent)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
         "--rootdir", str(tmp_path), str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=60, cwd=tmp_path)
    last = proc.stdout.strip().splitlines()[-1]
    counts = {word: int(n) for n, word in re.findall(r"(\d+) (passed|failed|skipped|error)", last)}
    counts["rc"] = proc.returncode
    counts["out"] = proc.stdout  # type: ignore[assignment]
    return counts


def test_outside_ci_real_part_tests_skip(tmp_path):
    c = run_suite(tmp_path, ci=None)
    assert (c.get("passed"), c.get("skipped"), c.get("failed")) == (1, 3, None), c["out"]
    assert c["rc"] == 0


def test_in_ci_real_part_tests_may_not_skip(tmp_path):
    c = run_suite(tmp_path, ci="true")
    # the uml self-skip fails, the missing gpsfake errors at set-up (pytest.fail in the hook);
    # the plain skip stays a skip
    assert (c.get("passed"), c.get("skipped"), c.get("failed"), c.get("error")) == (1, 1, 1, 1), \
        c["out"]
    assert "real-part test skipped in CI" in c["out"]
    assert "CI must run this real-part test, but: gpsfake not found" in c["out"]
    assert c["rc"] == 1


def test_shared_data_fixture_points_beside_the_repo(repo_root, shared_data):
    assert (repo_root / "pyproject.toml").is_file()
    assert shared_data == repo_root.parent / "shared" / "data" / "comma2k19-rav4"
    assert shared_data.is_dir() and any(shared_data.iterdir())
