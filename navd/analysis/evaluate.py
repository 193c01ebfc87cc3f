"""The filter against the simulator's truth: the paper's Results, reproduced, and more.

Everything here runs the same ``Pipeline`` the daemon runs, on the reference car's simulated
bus traffic (``navd.sim``), decoded through ``dbc/reference_car.dbc`` with its quantisation,
noise, sensor offset and the car's own (wrong by ~1 %) nominal wheel radius.

* ``paper_experiment``: as in the paper, position and heading observed every step (100 Hz)
  with white noise; reports for x, y and heading the RMS error as a fraction of the
  observation noise, the filter's own standard deviation as a fraction, and the NEES of
  (x, y, heading) against its 95 % chi-square band; the SKID alert against the simulated
  lock-up.
* ``gnss_experiment``: the same drive with the simulated receiver (NMEA at 10 Hz, 0.7 m white noise
  and a 1.2 m slowly varying bias per axis, 100 ms latency) fed through the NMEA parser as it arrives;
  its report also says which alerts the scenario raises, and when.

``navd evaluate`` prints these and writes the plots (the paper's Figures 4 and 5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navd.estimator import layout as L
from navd.config import Config, load_config
from navd.estimator.ekf import chi2_ppf, wrap_angle
from navd.estimator.inputs import PoseObservation
from navd.app.pipeline import Pipeline

REPO = Path(__file__).resolve().parents[2]
REFERENCE_CAR = REPO / "config" / "examples" / "reference-car.yaml"


def reference_config() -> Config:
    """The reference car's configuration (``config/examples/reference-car.yaml``)."""
    return load_config(REFERENCE_CAR)


def _frame(sim):
    """The local plane about the simulated drive's origin."""
    from navd.estimator.geo import LocalFrame

    lat0, lon0 = sim.origin[0], sim.origin[1]
    alt0 = sim.origin[2] if len(sim.origin) > 2 else 0.0
    return LocalFrame(lat0, lon0, alt0)


@dataclass
class Track:
    """Estimates sampled at times t (arrays), plus the alerts raised as (name, t_on, t_off)."""

    t: np.ndarray
    est: dict
    alerts: list = field(default_factory=list)
    nees: np.ndarray | None = None


def _alert_intervals(changes: list[tuple[float, str, bool]], t_end: float) -> list[tuple[str, float, float]]:
    """Alert changes (t, name, active) paired into (name, t_on, t_off), one still raised ending at
    ``t_end``; in order of raising."""
    on: dict[str, float] = {}
    out = []
    for t, name, active in changes:
        if active:
            on[name] = t
        elif name in on:
            out.append((name, on.pop(name), t))
    out += [(n, t0, t_end) for n, t0 in on.items()]
    return sorted(out, key=lambda r: r[1])


@dataclass
class PaperReport:
    """The paper's experiment: the errors as fractions of the observation noise, the NEES, the
    SKID alert against the lock-up (UTC s), the track and the truth for the figures."""

    sigma_xy: float
    sigma_psi: float
    rms_frac: dict  # x, y, heading: RMS error / observation noise, over the whole drive
    rms_frac_no_skid: dict  # the same outside the skid
    std_frac: dict  # mean filter std / observation noise
    nees_in_band: float  # fraction of samples with NEES inside the 95 % band
    nees_band: tuple
    lock_t: float | None  # first simulated front lock-up (UTC s)
    skid_alert_t: float | None  # first SKID alert (UTC s)
    false_skid_before_lock: bool
    alerts: list
    track: Track
    truth: dict

    def lines(self) -> list[str]:
        f = self.rms_frac
        g = self.rms_frac_no_skid
        s = self.std_frac
        lag = (self.skid_alert_t - self.lock_t) if (self.skid_alert_t and self.lock_t) else math.nan
        return [
            f"observation noise: position {self.sigma_xy} m, heading {math.degrees(self.sigma_psi):.2f} deg (every 10 ms)",
            f"RMS error / noise, whole drive:   x {f['x']:.3f}  y {f['y']:.3f}  heading {f['heading']:.3f}",
            f"RMS error / noise, outside skid:  x {g['x']:.3f}  y {g['y']:.3f}  heading {g['heading']:.3f}",
            f"filter std / noise (mean):        x {s['x']:.3f}  y {s['y']:.3f}  heading {s['heading']:.3f}",
            f"NEES (x, y, heading) inside its 95 % band [{self.nees_band[0]:.3f}, {self.nees_band[1]:.2f}]: "
            f"{100 * self.nees_in_band:.1f} % of samples",
            f"front lock-up at {self.lock_t - self.truth['t'][0]:.2f} s; SKID raised at "
            f"{(self.skid_alert_t or math.nan) - self.truth['t'][0]:.2f} s (after {lag:.3f} s); "
            f"false SKID before the lock-up: {self.false_skid_before_lock}",
        ]


def truth_spans(t: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """(first, last) times of each run of samples where ``on`` holds: the truth's slides and
    lock-ups, to set beside the alerts' spans."""
    d = np.diff(np.r_[0, np.asarray(on).astype(int), 0])
    return [(float(t[i]), float(t[j - 1])) for i, j in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]


def _feed_can_and(sim, pipe: Pipeline, extra: list, on_extra, sample_state) -> list[tuple[float, str, bool]]:
    """Merge the sim's CAN frames with extra (t, payload) events in time order, feed them, and
    collect the alert changes."""
    changes: list[tuple[float, str, bool]] = []
    frames = sim.can_frames
    i = j = 0
    nf, ne = len(frames), len(extra)
    while i < nf or j < ne:
        if j >= ne or (i < nf and frames[i].timestamp <= extra[j][0]):
            out = pipe.on_frame(frames[i])
            i += 1
        else:
            out = on_extra(extra[j])
            j += 1
        if out is not None:
            for name, active, _ in out.alert_changes:
                changes.append((out.state["t"], name, active))
            if out.state is not None and sample_state is not None:
                sample_state(out.state)
    return changes


def paper_experiment(seed: int = 0, sigma_xy: float = 1.0, sigma_psi: float = math.radians(2.0), sim=None,
                     config: Config | None = None) -> PaperReport:
    """The paper's experiment on the ``paper`` drive (or ``sim``): pose observed every step."""
    from navd.estimator.model import h_pose

    if sim is None:
        from navd.sim import simulate

        sim = simulate("paper", seed=seed)
    tr = sim.truth
    cfg = config or reference_config()
    pipe = Pipeline(cfg, frame=_frame(sim), gnss_expected=False)
    est = pipe.estimator
    rng = np.random.default_rng(1000 + seed)
    n = len(tr["t"])
    noise = rng.normal(size=(n, 3)) * [sigma_xy, sigma_xy, sigma_psi]
    extra = [(float(tr["t"][k]), k) for k in range(n)]
    rec = np.full((n, 6), np.nan)  # x, y, psi, std_x, std_y, std_psi
    nees = np.full(n, np.nan)
    z = np.empty(3)
    H = np.empty((3, L.N_STATE))

    def on_pose(ev):
        t, k = ev
        obs = PoseObservation(t, tr["x"][k] + noise[k, 0], tr["y"][k] + noise[k, 1],
                              wrap_angle(tr["psi"][k] + noise[k, 2]), sigma_xy, sigma_psi)
        est.process(obs)
        if est.ctl.pos_init:
            h_pose(est.ekf.x, est._controls(), est._p, z, H)
            Pz = H @ est.ekf.P @ H.T
            e = np.array([z[0] - tr["x"][k], z[1] - tr["y"][k], wrap_angle(z[2] - tr["psi"][k])])
            rec[k] = (z[0], z[1], z[2], math.sqrt(Pz[0, 0]), math.sqrt(Pz[1, 1]), math.sqrt(Pz[2, 2]))
            nees[k] = float(e @ np.linalg.solve(Pz, e))
        return None

    states: list[dict] = []
    changes = _feed_can_and(sim, pipe, extra, on_pose, states.append)
    t = tr["t"]
    rms, rms_ns, std, band, (lo, hi) = _paper_scores(tr, rec, nees, np.array([sigma_xy, sigma_xy, sigma_psi]))
    lock = np.flatnonzero(tr["wheel_locked_f"] > 0)
    lock_t = float(t[lock[0]]) if len(lock) else None
    alerts = _alert_intervals(changes, float(t[-1]))
    skid_on = [a[1] for a in alerts if a[0] == "SKID"]
    skid_t = skid_on[0] if skid_on else None
    false_before = bool(skid_on and lock_t is not None and skid_on[0] < lock_t)
    track = Track(t=t, est={"x": rec[:, 0], "y": rec[:, 1], "heading": rec[:, 2], "std_x": rec[:, 3],
                            "std_y": rec[:, 4], "std_heading": rec[:, 5]}, alerts=alerts, nees=nees)
    # the parameters and forces at the state output rate, for the figures
    track.est["states"] = states
    return PaperReport(sigma_xy, sigma_psi, rms, rms_ns, std, band, (lo, hi), lock_t, skid_t, false_before,
                       alerts, track, tr)


def _paper_scores(tr: dict, rec: np.ndarray, nees: np.ndarray, sig: np.ndarray) -> tuple:
    """RMS error / noise over the drive and outside the skid, mean std / noise (x, y, heading),
    and the share of NEES inside its 95 % band, with the band; the first second left out."""
    t = tr["t"]
    warm = t - t[0] >= 1.0  # the first second: the filter is initialising from the first fix
    ok = warm & np.isfinite(rec[:, 0])
    err = np.stack([rec[:, 0] - tr["x"], rec[:, 1] - tr["y"],
                    np.vectorize(wrap_angle)(rec[:, 2] - tr["psi"])], axis=1)
    names = ("x", "y", "heading")
    skid = tr["skid"] > 0
    rms = {nm: float(np.sqrt(np.mean(err[ok, i] ** 2)) / sig[i]) for i, nm in enumerate(names)}
    ns = ok & ~skid
    rms_ns = {nm: float(np.sqrt(np.mean(err[ns, i] ** 2)) / sig[i]) for i, nm in enumerate(names)}
    std = {nm: float(np.mean(rec[ok, 3 + i]) / sig[i]) for i, nm in enumerate(names)}
    lo, hi = chi2_ppf(0.025, 3), chi2_ppf(0.975, 3)
    band = float(np.mean((nees[ok] >= lo) & (nees[ok] <= hi)))
    return rms, rms_ns, std, band, (lo, hi)


@dataclass
class GnssReport:
    """A drive with the simulated receiver: errors in m and deg, the alerts as (name, t_on, t_off)
    in UTC s, the state outputs and the truth."""

    scenario: str
    mean_err_m: float  # estimate of G vs truth, whole drive after the first fix + 2 s
    p95_err_m: float
    raw_mean_err_m: float  # raw fixes (antenna) vs the true antenna position at their time
    antenna_mean_err_m: float  # estimated antenna position vs the true antenna position
    heading_rms_deg: float
    max_err_m: float
    alerts: list
    states: list
    truth: dict

    def lines(self) -> list[str]:
        from navd.sim import gnss as sim_gnss  # as simulate below: the simulator only when used

        return [
            f"{self.scenario}: GNSS at 10 Hz through NMEA ({sim_gnss.SIGMA_WHITE:g} m white noise and a "
            f"{sim_gnss.SIGMA_BIAS:g} m Gauss-Markov bias per axis, {sim_gnss.LATENCY * 1e3:.0f} ms latency)",
            f"raw fixes vs true antenna:        mean {self.raw_mean_err_m:.2f} m",
            f"estimated antenna vs true antenna: mean {self.antenna_mean_err_m:.2f} m",
            f"estimate of G vs truth:           mean {self.mean_err_m:.2f} m, p95 {self.p95_err_m:.2f} m, "
            f"max {self.max_err_m:.2f} m",
            f"heading error RMS (above 3 m/s):  {self.heading_rms_deg:.2f} deg",
        ]


def gnss_experiment(scenario: str = "paper", seed: int = 0, sim=None, config: Config | None = None) -> GnssReport:
    """``scenario`` (or ``sim``) with the simulated receiver's NMEA fed as it arrives."""
    from navd.gnss.nmea import NmeaParser

    if sim is None:
        from navd.sim import simulate

        sim = simulate(scenario, seed=seed)
    tr = sim.truth
    cfg = config or reference_config()
    pipe = Pipeline(cfg, frame=_frame(sim), gnss_expected=True)
    parser = NmeaParser(uere_m=cfg.gnss.uere_m, default_std_m=cfg.gnss.default_std_m,
                        stamp_latency_s=cfg.car.gnss_antenna.stamp_latency_s, source="nmea")
    extra = [(float(t), line) for t, line in sim.nmea]
    raw = []

    def on_line(ev):
        t, line = ev
        last = None
        for fix in parser.feed_line(line, t):
            raw.append(fix)
            last = pipe.on_fix(fix, line, t_now=t)
        return last

    states: list[dict] = []
    changes = _feed_can_and(sim, pipe, extra, on_line, states.append)
    t_tr = tr["t"]
    st_t = np.array([s["t"] for s in states])
    ex = np.array([s["x"] for s in states])
    ey = np.array([s["y"] for s in states])
    eh = np.array([s["heading"] for s in states])
    ax_ = np.array([s["antenna_x"] for s in states])
    ay_ = np.array([s["antenna_y"] for s in states])
    first_fix = raw[0].t if raw else t_tr[0]
    sel = st_t >= first_fix + 2.0
    tx = np.interp(st_t, t_tr, tr["x"])
    ty = np.interp(st_t, t_tr, tr["y"])
    tpsi = np.interp(st_t, t_tr, tr["psi"])
    txa = np.interp(st_t, t_tr, tr["x_ant"])
    tya = np.interp(st_t, t_tr, tr["y_ant"])
    err = np.hypot(ex - tx, ey - ty)[sel]
    aerr = np.hypot(ax_ - txa, ay_ - tya)[sel]
    # heading only while moving: at a standstill before the first course it is unknown
    moving = np.interp(st_t, t_tr, tr["speed"]) > 3.0
    herr = np.degrees(np.vectorize(wrap_angle)(eh - tpsi))[sel & moving]
    frame = _frame(sim)
    rerr = []
    for fx in raw:
        if not (math.isfinite(fx.lat) and math.isfinite(fx.lon)):
            continue  # a no-fix epoch (gnss-trouble's outage): nothing to compare
        e, nn, _ = frame.to_enu(fx.lat, fx.lon, 0.0)
        rerr.append(math.hypot(e - np.interp(fx.t, t_tr, tr["x_ant"]), nn - np.interp(fx.t, t_tr, tr["y_ant"])))
    return GnssReport(scenario, float(np.mean(err)), float(np.percentile(err, 95)), float(np.mean(rerr)),
                      float(np.mean(aerr)), float(np.sqrt(np.mean(herr**2))), float(np.max(err)),
                      _alert_intervals(changes, float(t_tr[-1])), states, tr)


def plot_paper(rep: PaperReport, out_dir: Path) -> list[Path]:
    """The paper's Figures 4 and 5: state errors with 2-sigma bounds; R, forces, stiffnesses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for draw, name in ((_fig4, "paper_fig4_errors.png"), (_fig5, "paper_fig5_parameters.png")):
        fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        draw(rep, axs)
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _fig4(rep: PaperReport, axs) -> None:
    """The errors of x, y and heading against their 2-sigma bounds."""
    tr = rep.truth
    t = rep.track.t - tr["t"][0]
    e = rep.track.est
    for ax, key, tkey, std, unit, scale in ((axs[0], "x", "x", "std_x", "m", 1.0), (axs[1], "y", "y", "std_y", "m", 1.0),
                                            (axs[2], "heading", "psi", "std_heading", "deg", 180 / math.pi)):
        err = e[key] - tr[tkey]
        if key == "heading":
            err = np.vectorize(wrap_angle)(err)
        ax.plot(t, err * scale, lw=0.6, label="error")
        ax.plot(t, 2 * e[std] * scale, "r--", lw=0.8, label="2 sigma")
        ax.plot(t, -2 * e[std] * scale, "r--", lw=0.8)
        ax.set_ylabel(f"{key} error ({unit})")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    axs[0].set_title("Errors and 2-sigma bounds (the paper's Figure 4)")
    axs[2].set_xlabel("time (s)")


def _fig5(rep: PaperReport, axs) -> None:
    """R, the lateral forces and the stiffnesses, estimated and true; the lock-up dotted."""
    tr = rep.truth
    t = rep.track.t - tr["t"][0]
    st = rep.track.est["states"]
    ts = np.array([s["t"] for s in st]) - tr["t"][0]
    axs[0].plot(ts, [s["R"] for s in st], label="R estimate")
    axs[0].plot(t, tr["R_roll"], "k--", lw=0.8, label="true rolling radius")
    axs[0].set_ylabel("R (m)")
    axs[0].legend(loc="upper left")
    axs[1].plot(ts, [s["F_yf"] for s in st], label="F_yf estimate")
    axs[1].plot(ts, [s["F_yr"] for s in st], label="F_yr estimate")
    axs[1].plot(t, tr["F_yf"], "--", lw=0.8, label="F_yf true")
    axs[1].plot(t, tr["F_yr"], "--", lw=0.8, label="F_yr true")
    axs[1].set_ylabel("lateral force (N)")
    axs[1].legend(loc="upper left", fontsize=8)
    axs[2].plot(ts, [s["C_af"] for s in st], label="C_af")
    axs[2].plot(ts, [s["C_ar"] for s in st], label="C_ar")
    axs[2].set_ylabel("stiffness (N/rad)")
    axs[2].set_xlabel("time (s)")
    axs[2].legend(loc="upper left")
    for ax in axs:
        ax.grid(alpha=0.3)
        if rep.lock_t:
            ax.axvline(rep.lock_t - tr["t"][0], color="m", lw=0.8, ls=":")
    axs[0].set_title("Tyre radius, forces and stiffnesses (the paper's Figure 5); dotted: lock-up")
