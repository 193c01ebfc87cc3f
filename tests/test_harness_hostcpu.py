"""``harness.uml.busiest_guest_process`` on a sampler file written here: which host process it
takes for navd's, and the rates it gives (truth: the CPU seconds written into the file)."""

from __future__ import annotations

import json

from harness.uml import busiest_guest_process


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_the_busiest_process_alive_before_the_play_is_taken(tmp_path):
    # t = 0..10 s, a sample each second. 100: UML's kernel (the leader); 200: navd, there from
    # the start to t = 9 s, 0.30 core user and 0.10 system; 300: canplayer, born at t = 2 s
    # (the play's start), 0.50 core user; 400: a process that ends at t = 6 s, 0.9 core
    rows = []
    for t in range(11):
        procs = {"100": [2.0 * t, 1.0 * t]}
        if t <= 9:  # navd is stopped as soon as the play is over: no sample after it
            procs["200"] = [0.3 * t, 0.1 * t]
        if t >= 2:
            procs["300"] = [0.5 * (t - 2), 0.0]
        if t <= 6:
            procs["400"] = [0.9 * t, 0.0]
        rows.append({"t": 1000.0 + t, "uml": 0.0, "busy": 0.0, "steal": 0.0, "ncores": 2, "leader": 100,
                     "procs": procs})
    path = tmp_path / "uml-host-cpu.jsonl"
    _write(path, rows)
    # over 3..9.5 s (the play ends at 9.5 s), alive since the play's start at 2 s: navd
    # (canplayer was born at 2 s, after), though no sample after 9.5 s has it
    got = busiest_guest_process(path, 1003.0, 1009.5, born_before=1001.5)
    assert got["pid"] == 200 and abs(got["user"] - 0.30) < 1e-9 and abs(got["system"] - 0.10) < 1e-9
    # without the birth rule canplayer, alive through 3..9 s, is the busiest
    assert busiest_guest_process(path, 1003.0, 1009.0)["pid"] == 300
    # a process that did not live through the span is never taken, nor the leader
    assert busiest_guest_process(path, 1000.0, 1005.0)["pid"] == 400
    assert busiest_guest_process(path, 1000.0, 1009.0)["pid"] == 200
    # no sample before the span: nothing to say
    assert busiest_guest_process(path, 999.0, 1005.0) is None
