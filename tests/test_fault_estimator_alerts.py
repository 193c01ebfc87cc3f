"""ESTIMATE_DEGRADED says why when the CAN inputs are stale (issue 24, section 5): the fault
drives of ``tests/test_fault_estimator.py``, read for the alert and its reason."""

from __future__ import annotations

import numpy as np
import pytest

from test_fault_estimator import control_ids, run_drive, sim  # noqa: F401 - fixtures

pytestmark = pytest.mark.slow


def test_can_silent_raises_estimate_degraded_with_its_reason(sim):  # noqa: F811
    """CAN silent from 5 to 9 s: ESTIMATE_DEGRADED with "can inputs stale" exactly while the
    inputs are stale (it cleared 1 s after, its min_off), never that reason otherwise."""
    t0 = sim.truth["t"][0]
    run = run_drive(sim, [m for m in sim.can_frames if not t0 + 5.0 <= m.timestamp < t0 + 9.0])
    stale = np.array([bool(s) for s in run.stale])
    assert stale.sum() > 30
    assert all("can inputs stale" in run.reasons[i] for i in np.flatnonzero(stale))
    assert run.degraded[stale].all()
    assert not any("can inputs stale" in r for r, s in zip(run.reasons, stale) if not s)
    assert not run.degraded[run.t > t0 + 9.0 + 1.2].any()


def test_no_can_raises_estimate_degraded_all_along(sim, control_ids):  # noqa: F811
    run = run_drive(sim, [m for m in sim.can_frames if m.arbitration_id not in control_ids])
    assert all("can inputs stale" in r for r in run.reasons) and run.degraded.all()
