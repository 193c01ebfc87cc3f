"""``harness.uml.UmlResult.from_outdir`` on a results folder written here, as a boot's init
leaves it (truth: the values written into its files)."""

from __future__ import annotations

import math

import pytest

from harness import UmlBootError
from harness.uml import UmlResult


def _outdir(tmp_path, status: str, t_script: str | None = "1000.5", t_end: str | None = "1003.0"):
    (tmp_path / "uml-status").write_text(status)
    (tmp_path / "uml-stdout.txt").write_text("out\n")
    (tmp_path / "uml-stderr.txt").write_bytes(b"err \xff\n")  # not UTF-8: replaced, not an error
    for name, text in (("uml-t-script", t_script), ("uml-t-end", t_end)):
        if text is not None:
            (tmp_path / name).write_text(text)
    return tmp_path


def test_the_status_output_and_times_are_read_back(tmp_path):
    r = UmlResult.from_outdir(_outdir(tmp_path, "3\n"), console="c", t_host0=1000.0, elapsed=4.0)
    assert (r.status, r.stdout, r.stderr, r.console) == (3, "out\n", "err \ufffd\n", "c")
    assert r.boot_s == pytest.approx(0.5) and r.script_s == pytest.approx(2.5) and r.elapsed_s == 4.0
    with pytest.raises(AssertionError, match="exited 3"):
        r.check()
    assert UmlResult.from_outdir(_outdir(tmp_path, "-1"), console="", t_host0=1000.0, elapsed=1.0).status == -1


def test_a_script_that_never_started_has_no_times(tmp_path):
    r = UmlResult.from_outdir(_outdir(tmp_path, "0", t_script=None, t_end="garbage"), console="",
                              t_host0=1000.0, elapsed=1.0)
    assert r.status == 0 and math.isnan(r.boot_s) and math.isnan(r.script_s)
    assert r.check() is r


def test_a_status_that_is_no_number_names_the_file(tmp_path):
    with pytest.raises(UmlBootError, match=r"uml-status holds 'Kernel panic', not a status"):
        UmlResult.from_outdir(_outdir(tmp_path, "Kernel panic"), console="", t_host0=0.0, elapsed=1.0)
