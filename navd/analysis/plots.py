"""The report's plots, one method of ``Plots`` each, as base64 PNG.

Every series is decimated to at most ``MAX_POINTS`` points (the facts use every sample). The
plots need matplotlib (the ``review`` extra), imported only when a report is written.
"""

from __future__ import annotations

import base64
import io

import numpy as np

from navd.analysis.logdata import LogData, ReviewError
from navd.analysis.summary import DriveFacts, fmt, slip_threshold_deg
from navd.estimator.alerts import ALERT_NAMES
from navd.textsafe import printable

#: points per plotted series at most
MAX_POINTS = 4000


def _matplotlib():
    try:
        import matplotlib
    except ImportError as exc:
        raise ReviewError("the report's plots need matplotlib: pip install 'navd[review]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def decimate(n: int, max_points: int = MAX_POINTS) -> slice:
    """A stride slice keeping at most ``max_points`` of ``n`` samples."""
    return slice(None, None, max(1, -(-n // max_points)))


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


_ALERT_COLOURS = {"SKID": "#d62728", "SLIP_FRONT": "#ff7f0e", "SLIP_REAR": "#e377c2",
                  "TRACTION_RISK_FRONT": "#8c564b", "TRACTION_RISK_REAR": "#9467bd",
                  "GNSS_LOST": "#7f7f7f", "ESTIMATE_DEGRADED": "#9a9a00"}


def _shade_outages(ax, f: DriveFacts) -> None:
    for i, (a, b) in enumerate(f.outages):
        ax.axvspan(a, b, color="0.85", zorder=0, label="GNSS outage" if i == 0 else None)


class Plots:
    """One method per plot; each returns a base64 PNG or None when the log has no such data."""

    def __init__(self, data: LogData, facts: DriveFacts):
        self.plt = _matplotlib()
        self.d = data
        self.f = facts
        self.t0 = data.t_first or 0.0
        st = data.state
        self.sl = decimate(len(st["t"]))
        self.ts = st["t"][self.sl] - self.t0

    def _fig(self, h: float = 3.6, rows: int = 1, sharex: bool = True):
        fig, ax = self.plt.subplots(rows, 1, figsize=(12, h), sharex=sharex, squeeze=False)
        return fig, [a[0] for a in ax]

    def _finish(self, fig, axs, ylabel=None, legend=True):
        for ax in axs:
            ax.grid(alpha=0.3)
            ax.set_xlim(0, max(self.f.duration_s, 1e-3))
            if legend and ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
        axs[-1].set_xlabel("time since start of log (s)")
        fig.tight_layout()
        return _png(fig)

    def s(self, key: str) -> np.ndarray:
        return self.d.state[key][self.sl]

    def alerts(self) -> str:
        names = list(ALERT_NAMES) + sorted({a.name for a in self.f.alerts} - set(ALERT_NAMES))
        fig, (ax,) = self._fig(h=0.45 * len(names) + 1.2)
        for a in self.f.alerts:
            y = names.index(a.name)
            ax.broken_barh([(a.t_on, a.duration(self.f.duration_s))], (y - 0.35, 0.7),
                           color=_ALERT_COLOURS.get(a.name, "C0"))
        ax.set_yticks(range(len(names)), [printable(n, 40) for n in names])  # a log's names: no control bytes
        ax.set_ylim(len(names) - 0.5, -0.5)
        ax.set_title("Alerts: raised (bar) to cleared" + ("" if self.f.alerts else " (none raised)"))
        return self._finish(fig, [ax], legend=False)

    def gnss(self) -> str | None:
        fx = self.d.fixes
        if len(fx["t"]) == 0:
            return None
        fig, (ax,) = self._fig()
        # only fixes with a position: a "no fix" report's nominal std would flatten the scale
        pos = np.isfinite(fx["lat"]) & np.isfinite(fx["lon"]) & (np.nan_to_num(fx["mode"], nan=3) >= 2)
        tf = fx["t"][pos] - self.t0
        se, sn = fx["std_east"][pos], fx["std_north"][pos]
        sl = decimate(len(tf))
        _shade_outages(ax, self.f)
        ax.plot(tf[sl], se[sl], ".", ms=3, label="std east (m)")
        ax.plot(tf[sl], sn[sl], ".", ms=3, label="std north (m)")
        top = np.nanmax(np.concatenate([se, sn, [1.0]]))
        if self.d.fix_rejections:
            tr = np.array([r[0] for r in self.d.fix_rejections]) - self.t0
            ax.plot(tr, np.full(len(tr), top * 1.05), "rx", ms=7, label="rejected (sanity)")
        g = self.d.innovations.get("gnss_pos")
        if g is not None and g.gated.any():
            tg = g.t[g.gated] - self.t0
            ax.plot(tg, np.full(len(tg), top * 1.1), "v", color="m", ms=6, label="gated by the filter")
        ax.set_ylim(0, top * 1.2)
        ax.set_ylabel("fix std (m)")
        ax.set_title(f"GNSS quality: {self.f.n_fixes} fixes, {len(self.f.outages)} outages (grey), "
                     f"{self.f.fixes_rejected} rejected, {self.f.fixes_gated} gated")
        return self._finish(fig, [ax])

    def trajectory(self) -> str | None:
        st = self.d.state
        if not np.isfinite(st["x"]).any():
            return None
        fig, ax = self.plt.subplots(figsize=(12, 7.5))
        fe, fn = fix_enu(self.d)
        if len(fe):
            sl = decimate(len(fe))
            ax.plot(fe[sl], fn[sl], ".", ms=3, color="C0", alpha=0.6, label="GNSS fixes (antenna)")
        ax.plot(self.s("x"), self.s("y"), "-", lw=1.6, color="C3", label="estimate (G)")
        named: set[str] = set()
        for a in self.f.alerts:
            i = int(np.clip(np.searchsorted(st["t"], a.t_on + self.t0), 0, len(st["t"]) - 1))
            ax.plot(st["x"][i], st["y"][i], "o", ms=8, mfc="none", mew=1.5, color=_ALERT_COLOURS.get(a.name, "k"))
            if a.name in named:  # one label per alert name: repeated labels pile up unreadably
                continue
            named.add(a.name)
            ax.annotate(printable(a.name, 40), (st["x"][i], st["y"][i]), xytext=(6, 6), textcoords="offset points", fontsize=8,
                        color=_ALERT_COLOURS.get(a.name, "k"))
        ax.plot(st["x"][0], st["y"][0], "k^", ms=8, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title("Trajectory (ENU about the estimator's origin); circles: alerts raised (first one labelled)")
        fig.tight_layout()
        return _png(fig)

    def speed(self) -> str | None:
        fig, (ax,) = self._fig()
        v = self.s("speed")
        sd = self.s("std_speed")
        fx = self.d.fixes
        if np.isfinite(fx["speed"]).any():
            sl = decimate(len(fx["t"]))
            ax.plot(fx["t"][sl] - self.t0, fx["speed"][sl], ".", ms=2.5, color="C0", alpha=0.6, label="GNSS")
        if np.isfinite(sd).any():
            ax.fill_between(self.ts, v - 2 * sd, v + 2 * sd, color="C3", alpha=0.2, lw=0, label="+-2 sigma")
        ax.plot(self.ts, v, color="C3", lw=1.3, label="estimate", zorder=3)
        _shade_outages(ax, self.f)
        ax.set_ylabel("speed (m/s)")
        ax.set_title(f"Speed: {fmt(self.f.speed_min)} to {fmt(self.f.speed_max)} m/s")
        return self._finish(fig, [ax])

    def heading(self) -> str | None:
        fig, (ax,) = self._fig()
        h = np.degrees(np.unwrap(np.nan_to_num(self.s("heading"))))
        ax.plot(self.ts, h, color="C3", lw=1.2, label="heading (body)")
        c = self.s("course")
        if np.isfinite(c).any():
            ax.plot(self.ts, np.degrees(np.unwrap(np.nan_to_num(c))), color="C2", lw=0.9, ls="--",
                    label="course (travel)")
        ax.set_ylabel("deg, CCW from east (unwrapped)")
        ax.set_title("Heading and course")
        _shade_outages(ax, self.f)
        return self._finish(fig, [ax])

    def radius(self) -> str | None:
        fig, (ax,) = self._fig()
        r, rel = self.d.state["R"], self.d.state["R_rel"]
        ok = np.isfinite(r) & np.isfinite(rel) & (rel > 0)
        ax.plot(self.ts, self.s("R"), color="C0", lw=1.2, label="R estimate")
        if ok.any():
            # R/nominal is R on another scale: one curve, a second axis, not two curves on top
            nominal = float(np.median(r[ok] / rel[ok]))
            ax.axhline(nominal, color="k", lw=0.8, ls=":", label=f"nominal {nominal:.4f} m")
            sec = ax.secondary_yaxis("right", functions=(lambda x: x / nominal, lambda q: q * nominal))
            sec.set_ylabel("R / nominal")
        for i, a in enumerate(x for x in self.f.alerts if x.name == "SKID"):
            ax.axvspan(a.t_on, a.t_on + a.duration(self.f.duration_s), color="#d62728", alpha=0.15,
                       label="SKID" if i == 0 else None)
        ax.set_ylabel("R (m)")
        ax.set_title("Front tyre rolling radius R (left) and R/nominal (right)")
        return self._finish(fig, [ax])

    def stiffness(self) -> str | None:
        fig, (ax,) = self._fig()
        ax.plot(self.ts, self.s("C_af") / 1e3, lw=1.2, label="C_af (front)")
        ax.plot(self.ts, self.s("C_ar") / 1e3, lw=1.2, label="C_ar (rear)")
        ax.set_ylabel("cornering stiffness (kN/rad)")
        ax.set_title("Cornering stiffnesses")
        return self._finish(fig, [ax])

    def slip(self) -> str | None:
        fig, (ax,) = self._fig()
        ax.plot(self.ts, np.degrees(self.s("alpha_f")), lw=1.0, label="alpha_f (front)")
        ax.plot(self.ts, np.degrees(self.s("alpha_r")), lw=1.0, label="alpha_r (rear)")
        thr = slip_threshold_deg(self.d)
        for y in (thr, -thr):
            ax.axhline(y, color="r", ls="--", lw=0.8, label=f"+-{thr:g} deg" if y > 0 else None)
        ax.set_ylabel("slip angle (deg)")
        ax.set_title(f"Slip angles, with the {thr:g} deg alert lines")
        return self._finish(fig, [ax])

    def innovations(self) -> str | None:
        kinds = sorted(self.d.innovations)
        if not kinds:
            return None
        rows = [(k, j) for k in kinds for j in range(self.d.innovations[k].innovation.shape[1])]
        fig, axs = self._fig(h=2.1 * len(rows) + 0.6, rows=len(rows))
        units = {"gnss_pos": "m", "speed": "m/s", "heading": "rad", "course": "rad"}
        comp = {"gnss_pos": ("east", "north")}
        for ax, (k, j) in zip(axs, rows):
            inn = self.d.innovations[k]
            sl = decimate(len(inn.t))
            t = inn.t[sl] - self.t0
            e, s, g = inn.innovation[sl, j], inn.std[sl, j], inn.gated[sl]
            ax.fill_between(t, -2 * s, 2 * s, color="0.8", lw=0, label="+-2 sigma", step="mid")
            ax.plot(t[~g], e[~g], ".", ms=2.5, color="C0", label="accepted")
            lim = 3 * np.nanpercentile(np.abs(s), 95) if np.isfinite(s).any() else 0.0
            if lim > 0:
                ax.set_ylim(-lim, lim)
            if g.any():
                # a gated innovation is often far outside the band: pin it to the edge, still seen
                eg = np.clip(e[g], -0.93 * lim, 0.93 * lim) if lim > 0 else e[g]
                ax.plot(t[g], eg, "x", ms=7, mew=1.5, color="r", label="gated", zorder=4)
            name = comp.get(k, ())[j] if j < len(comp.get(k, ())) else (str(j) if inn.innovation.shape[1] > 1 else "")
            ax.set_ylabel(f"{printable(k, 40)} {name}\n({units.get(k, '')})".replace("  ", " "), fontsize=9)
        axs[0].set_title("Innovations against +-2 sigma (innovation_std); gated ones in red (clipped)")
        return self._finish(fig, axs)


def fix_enu(data: LogData) -> tuple[np.ndarray, np.ndarray]:
    """The received fixes in the estimate's ENU frame (m): the tangent plane at a state whose
    lat/lon and x/y are both known, shifted by that state's x/y."""
    from navd.estimator.geo import LocalFrame

    st, fx = data.state, data.fixes
    ok = np.isfinite(st["lat"]) & np.isfinite(st["lon"]) & np.isfinite(st["x"])
    has = np.isfinite(fx["lat"]) & np.isfinite(fx["lon"])
    if not ok.any() or not has.any():
        return np.empty(0), np.empty(0)
    i = int(np.flatnonzero(ok)[0])
    frame = LocalFrame(st["lat"][i], st["lon"][i], 0.0)
    e = np.empty(int(has.sum()))
    n = np.empty_like(e)
    for k, (la, lo) in enumerate(zip(fx["lat"][has], fx["lon"][has])):
        e[k], n[k], _ = frame.to_enu(la, lo, 0.0)
    return e + st["x"][i], n + st["y"][i]
