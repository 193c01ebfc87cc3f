"""The daemon's words: the human status line, the sd_notify STATUS= text, the alert lines."""

from __future__ import annotations

import math
import time
from typing import Any, TextIO

from navd.app.pipeline import GNSS_DEAD_RECKONING, GNSS_LOST, GNSS_NONE, GNSS_OK

GNSS_NAMES = {GNSS_NONE: "none", GNSS_LOST: "lost", GNSS_OK: "ok", GNSS_DEAD_RECKONING: "dead reckoning"}


class DaemonText:
    """The ``Daemon``'s methods that say how it is (a class of its own so that each file reads
    by job): they read its ``pipeline``, ``sources``, ``timebase``, ``navlog`` and bus state."""

    config: Any
    pipeline: Any
    sources: list
    timebase: Any
    navlog: Any
    logging_enabled: bool
    bus_state: str
    quiet: bool
    out: TextIO
    _stalled: bool
    clock: Any

    def _gnss_sources_text(self) -> str:
        """The status's ``gnss_source``: each source's name and state, or "can" / "none"."""
        if self.sources:
            return ",".join(f"{s.name}:{s.state}" for s in self.sources)
        if any(s.type == "can" for s in self.config.gnss.sources):
            return "can"
        return "none"

    def _gnss_text(self) -> str:
        pipe = self.pipeline
        g = GNSS_NAMES.get(pipe.gnss_state(self.clock()), "?")
        src = self._gnss_sources_text()
        if g == "ok":
            return f"GNSS ok ({src})"
        if src == "none":  # no source at all: "none" is never a source's name and state
            return "GNSS none: dead reckoning"
        return f"GNSS {g} ({src}): dead reckoning"

    def _bus_text(self) -> str:
        return f"bus {self.config.can.channel} {self.bus_state}"

    def status_line(self) -> str:
        """One human line: time, bus, GNSS, speed, heading, position std, active alerts."""
        pipe = self.pipeline
        now = self.clock()
        parts = [_hms(now), self._bus_text(), self._gnss_text()]
        s = pipe.last_state if pipe is not None else None
        if s is not None:
            parts.append(f"{s['speed']:5.1f} m/s hdg {math.degrees(s['heading']):6.1f} deg "
                         f"std {max(s['std_x'], s['std_y']):.1f} m")
        else:
            parts.append("no estimate yet")
        active = [n for n, (on, _) in pipe.estimator.alerts.state().items() if on] if pipe else []
        why = pipe.estimator.alerts.degraded_reasons if pipe else ()
        parts.append("alerts: " + (", ".join(f"{n} ({', '.join(why)})" if n == "ESTIMATE_DEGRADED" and why else n
                                             for n in active) if active else "none"))
        parts.extend(self._trouble())
        if self.navlog is not None:
            fl = self.navlog.flags()
            if fl["log_disk_full"] or fl["log_dropped"]:
                parts.append(f"log: disk full, {fl['log_dropped']} dropped" if fl["log_disk_full"]
                             else f"log: {fl['log_dropped']} dropped")
        elif self.logging_enabled:
            parts.append("log: off (cannot open)")
        return " | ".join(parts)

    def notify_text(self) -> str:
        """The sd_notify STATUS= text: bus, GNSS, speed, alerts."""
        pipe = self.pipeline
        s = pipe.last_state
        active = [n for n, (on, _) in pipe.estimator.alerts.state().items() if on]
        speed = f"{s['speed']:.1f} m/s" if s is not None else "no estimate"
        return " | ".join([self._bus_text(), self._gnss_text(), speed,
                           "alerts: " + (", ".join(active) if active else "none"), *self._trouble()])

    def _trouble(self) -> list[str]:
        """The status's words for a stalled estimator and a stepped wall clock."""
        out = []
        if self._stalled:
            out.append("STALLED: no state while the inputs decode")
        tb = self.timebase
        if tb is not None and tb.steps:
            out.append(f"clock: stepped {len(tb.steps)}x, wall {tb.wall_minus_navd():+.3f} s from navd's")
        return out

    def _print(self, line: str) -> None:
        if self.quiet:
            return
        try:
            print(line, file=self.out, flush=True)
        except (OSError, ValueError):
            pass  # a closed terminal must not stop navd


def _hms(t: float) -> str:
    if not math.isfinite(t):
        return "--:--:--.-"
    return time.strftime("%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 10)}"


def _alert_detail(name: str, s: dict | None, reasons: tuple[str, ...] = ()) -> str:
    if s is None:
        return ""
    if name == "SKID":
        return f": {s['speed']:.1f} m/s, R/nominal {s['R_rel']:.2f}, wheel locked {s['wheel_locked']}"
    if name == "ESTIMATE_DEGRADED" and reasons:
        return f": {', '.join(reasons)}, {s['speed']:.1f} m/s"
    return f": {s['speed']:.1f} m/s"

