"""Run a shell script inside User-Mode Linux, where the kernel has real SocketCAN (vcan).

The development and CI kernels have no CAN; ``linux.uml`` is a Linux kernel run as an ordinary
process, with the host's root seen read-only through hostfs, so the host's Python, venv and
can-utils run unchanged inside it. Recipe and measurements: ``shared/design/vcan-uml.md``.

One run:

1. the host writes ``uml-init.sh`` (from ``init_plain.sh.in``) and ``uml-script.sh`` to
   ``outdir`` and starts ``linux.uml`` with the init script as PID 1;
2. inside, the init mounts proc/sys/devtmpfs/devpts and tmpfs on /run, /tmp, /var/tmp, mounts
   ``outdir`` (a host folder, writable), loads can, can-raw, can-bcm, can-dev and vcan, creates
   and raises the asked vcan interfaces and ``lo``, runs the script with stdout/stderr to
   ``outdir/uml-stdout.txt`` / ``uml-stderr.txt``, writes its exit status to
   ``outdir/uml-status`` and halts;
3. the host reads the status back: the UML process's own exit code does not carry it.

Several runs may go at once: each has its own umid, its own ``uml_dir`` (mconsole socket, pid
file) and its own memory file, which UML maps from ``$TMPDIR`` (picked by
:func:`memory_dir`).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from . import UmlBootError, UmlTimeout

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent

UML_KERNEL = "linux.uml"
UML_MODULES = Path("/usr/lib/uml/modules")
#: the kernel ``./dev setup`` chose for this host (``harness.umlfetch``): a file holding the path
#: of a ``linux.uml``, written when Debian's own does not boot here and a newer one was fetched
UML_CHOICE = REPO / ".venv" / "uml" / "kernel"

#: the CAN modules every run loads (relative to the modules' ``kernel/`` folder)
CAN_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)


@dataclass
class UmlResult:
    """What one UML run left behind.

    ``status`` is the script's exit status; ``boot_s`` is host start to the script's first line
    (seconds, wall clock; UML's clock follows the host's), ``script_s`` the script's own run
    time, ``elapsed_s`` host start to the UML process's exit.
    """

    status: int
    stdout: str
    stderr: str
    console: str
    outdir: Path
    boot_s: float
    script_s: float
    elapsed_s: float

    def check(self) -> "UmlResult":
        """Raise AssertionError naming the status and the output tails unless status is 0."""
        if self.status != 0:
            raise AssertionError(
                f"script inside UML exited {self.status} (outdir {self.outdir})\n"
                f"--- stdout tail ---\n{_tail(self.stdout)}\n"
                f"--- stderr tail ---\n{_tail(self.stderr)}"
            )
        return self

    @classmethod
    def from_outdir(cls, outdir: Path, *, console: str, t_host0: float, elapsed: float) -> "UmlResult":
        """The result of a boot that wrote ``outdir/uml-status`` (``boot`` saw to that): the
        script's status, output and the times its init stamped (``uml-t-script``, ``uml-t-end``).
        Raises UmlBootError when the status file holds no number."""
        t_script = _read_float(outdir / "uml-t-script")
        t_end = _read_float(outdir / "uml-t-end")
        status_text = (outdir / "uml-status").read_text().strip()
        if not status_text.lstrip("-").isdigit():
            raise UmlBootError(f"{outdir}/uml-status holds {status_text!r}, not a status")
        return cls(
            status=int(status_text),
            stdout=(outdir / "uml-stdout.txt").read_text(errors="replace"),
            stderr=(outdir / "uml-stderr.txt").read_text(errors="replace"),
            console=console,
            outdir=outdir,
            boot_s=(t_script - t_host0) if t_script else float("nan"),
            script_s=(t_end - t_script) if (t_script and t_end) else float("nan"),
            elapsed_s=elapsed,
        )


def _tail(text: str, lines: int = 40) -> str:
    return "\n".join(text.splitlines()[-lines:])


def system_kernel() -> str | None:
    """Path of the system's UML kernel (Debian's package), or None."""
    return shutil.which(UML_KERNEL) or (
        "/usr/bin/linux.uml" if os.access("/usr/bin/linux.uml", os.X_OK) else None
    )


def chosen_kernel() -> str | None:
    """The kernel ``./dev setup`` recorded for this host (``UML_CHOICE``), or None."""
    try:
        return UML_CHOICE.read_text().strip() or None
    except OSError:
        return None


def uml_kernel() -> str | None:
    """Path of the UML kernel binary to boot, or None: ``$NAVD_UML_KERNEL``, else the one
    ``./dev setup`` chose for this host (``UML_CHOICE``), else the system's."""
    env = os.environ.get("NAVD_UML_KERNEL")
    if env:
        return env if os.access(env, os.X_OK) else None
    chosen = chosen_kernel()
    if chosen and os.access(chosen, os.X_OK):
        return chosen
    return system_kernel()


def kernel_version(kernel: str) -> str:
    """What ``linux.uml --version`` prints (its release, e.g. ``6.1.176``), or "?"."""
    try:
        return subprocess.run([kernel, "--version"], capture_output=True, text=True,
                              timeout=30).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def uml_modules(kernel: str | None = None) -> Path | None:
    """The ``kernel/`` folder of the modules that go with ``kernel`` (default
    :func:`uml_kernel`): beside it for a kernel unpacked as a Debian package's tree
    (``ROOT/usr/bin/linux.uml`` with ``ROOT/usr/lib/uml/modules``), else the system's; the
    version folder named by ``linux.uml --version`` where there is one, else the only one."""
    kernel = kernel or uml_kernel()
    if kernel is None:
        return None
    base = UML_MODULES
    beside = Path(kernel).resolve().parent.parent / "lib" / "uml" / "modules"
    if beside.is_dir():
        base = beside
    if not base.is_dir():
        return None
    versions = sorted(d for d in base.iterdir() if (d / "kernel").is_dir())
    ver = kernel_version(kernel)
    for d in versions:
        if d.name == ver:
            return d / "kernel"
    return versions[0] / "kernel" if len(versions) == 1 else None


def uml_unavailable_reason(kernel: str | None = None) -> str | None:
    """None when ``kernel`` (default :func:`uml_kernel`) with the vcan module can run here, else
    why not (for a skip message)."""
    if sys.platform != "linux":
        return "User-Mode Linux needs a Linux host"
    kernel = kernel or uml_kernel()
    if kernel is None:
        return "linux.uml not found (apt-get install user-mode-linux, or run ./dev setup as root)"
    modules = uml_modules(kernel)
    if modules is None:
        return f"no kernel modules found for {kernel} (beside it, or under {UML_MODULES})"
    missing = [m for m in CAN_MODULES if not (modules / m).is_file()]
    if missing:
        return f"UML modules missing under {modules}: {', '.join(missing)}"
    if shutil.which("ip") is None and not os.access("/usr/sbin/ip", os.X_OK):
        return "ip (iproute2) not found"
    return None


def uml_available() -> bool:
    """True when :func:`run_in_uml` can boot here."""
    return uml_unavailable_reason() is None


def kernel_and_modules(kernel: str | None = None) -> tuple[str, Path]:
    """``kernel`` (default :func:`uml_kernel`) and its modules' ``kernel/`` folder, for an init
    template's ``@MODULES@``; raises UmlBootError saying why when either is missing."""
    kernel = kernel or uml_kernel()
    modules = uml_modules(kernel) if kernel else None
    if kernel is None or modules is None:
        raise UmlBootError(uml_unavailable_reason(kernel) or f"no kernel modules found for {kernel}")
    return kernel, modules


def _parse_mem(mem: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    mem = mem.strip().upper()
    if mem and mem[-1] in units:
        return int(float(mem[:-1]) * units[mem[-1]])
    return int(mem)


def memory_dir(mem: str = "1G") -> str:
    """Folder for UML's memory file: UML maps its whole RAM, executable, from a file in $TMPDIR.

    Prefer ``$NAVD_UML_TMPDIR``, then /dev/shm (tmpfs: no disk writes), then the system temp
    folder; each must be writable, not ``noexec``, and have room for ``mem`` with a margin (the
    file is sparse, so several runs can share one folder while their touched pages fit).
    """
    need = int(_parse_mem(mem) * 1.25)
    candidates = [os.environ.get("NAVD_UML_TMPDIR"), "/dev/shm", tempfile.gettempdir(), "/var/tmp"]
    for cand in candidates:
        if not cand or not os.path.isdir(cand) or not os.access(cand, os.W_OK):
            continue
        st = os.statvfs(cand)
        if st.f_flag & getattr(os, "ST_NOEXEC", 8):
            continue
        if st.f_bavail * st.f_frsize >= need:
            return cand
    raise UmlBootError(f"no folder with {need >> 20} MiB free and exec allowed for UML's memory "
                       f"file among {[c for c in candidates if c]}; set NAVD_UML_TMPDIR")


def default_path() -> str:
    """PATH inside UML: the running Python's bin folder (the repo's .venv under ./dev test),
    then the repo's .venv, then the system folders."""
    parts = [str(Path(sys.executable).parent), str(REPO / ".venv" / "bin"),
             "/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin"]
    seen: list[str] = []
    for p in parts:
        if p not in seen:
            seen.append(p)
    return ":".join(seen)


def render_template(name: str, values: dict[str, str]) -> str:
    """Fill ``@KEY@`` placeholders of the template ``HERE/name``; every key must be used."""
    text = (HERE / name).read_text()
    for key, val in values.items():
        tag = f"@{key}@"
        if tag not in text:
            raise KeyError(f"{name}: placeholder {tag} not in template")
        text = text.replace(tag, val)
    leftover = re.findall(r"@[A-Z_]+@", text)
    if leftover:
        raise KeyError(f"{name}: unfilled placeholders {leftover}")
    return text


def env_lines(env: dict[str, str] | None) -> str:
    """``export K=V`` lines, shell-quoted."""
    lines = []
    for key, val in (env or {}).items():
        if not key.isidentifier():
            raise ValueError(f"environment variable name {key!r} is not a shell identifier")
        lines.append(f"export {key}={shlex.quote(val)}")
    return "\n".join(lines) or ":"


def boot(init: Path, *, outdir: Path, timeout: float, mem: str, status_file: Path,
         extra_args: tuple[str, ...] = (), kernel: str | None = None) -> tuple[float, str]:
    """Boot ``kernel`` (default :func:`uml_kernel`) with ``init`` as PID 1 and wait for it to exit.

    Returns (elapsed seconds, console text). Raises :class:`UmlTimeout` (after killing the whole
    UML process group) when it runs past ``timeout`` seconds, :class:`UmlBootError` when it
    exits without ``status_file`` having been written.
    """
    kernel = kernel or uml_kernel()
    if kernel is None:
        raise UmlBootError(uml_unavailable_reason() or "linux.uml not found")
    console_path = outdir / "uml-console.log"
    umid = f"navd-{uuid.uuid4().hex[:12]}"
    # short path: uml_dir holds the mconsole unix socket (108-byte limit on its path)
    uml_dir = tempfile.mkdtemp(prefix="uml-", dir="/tmp" if os.path.isdir("/tmp") else None)
    env = dict(os.environ)
    env["TMPDIR"] = memory_dir(mem)
    cmd = [kernel, f"mem={mem}", f"umid={umid}", f"uml_dir={uml_dir}", "root=/dev/root",
           "rootfstype=hostfs", "hostfs=/", "ro", f"init={init}", "con=null",
           "con0=fd:0,fd:1", *extra_args]
    t0 = time.monotonic()
    try:
        with open(console_path, "wb") as console, open(os.devnull, "rb") as devnull:
            proc = subprocess.Popen(cmd, stdin=devnull, stdout=console, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True)
            try:
                with HostCpuSampler(proc.pid, outdir / "uml-host-cpu.jsonl"):
                    proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                _kill_group(proc)
                text = console_path.read_text(errors="replace")
                raise UmlTimeout(
                    f"UML run in {outdir} passed its {timeout:.0f} s timeout and was killed\n"
                    f"--- console tail ({console_path}) ---\n{_tail(text)}"
                    + _script_tails(outdir)
                ) from None
            # UML's helper processes share its group; make sure none outlives the run
            _kill_group(proc, only_leftovers=True)
    finally:
        shutil.rmtree(uml_dir, ignore_errors=True)
    elapsed = time.monotonic() - t0
    text = console_path.read_text(errors="replace")
    if not status_file.is_file():
        raise UmlBootError(
            f"UML exited with code {proc.returncode} after {elapsed:.1f} s without writing "
            f"{status_file}\n--- console tail ({console_path}) ---\n{_tail(text)}"
            + _script_tails(outdir)
        )
    return elapsed, text


def _script_tails(outdir: Path) -> str:
    out = ""
    for name in ("uml-stdout.txt", "uml-stderr.txt"):
        p = outdir / name
        if p.is_file():
            out += f"\n--- {name} tail ---\n{_tail(p.read_text(errors='replace'))}"
    return out


class HostCpuSampler:
    """Every ``every`` s while a UML boot runs, one line of ``path`` (JSON): the host's wall
    time ``t``, the CPU seconds of the boot's process group ``uml`` (its live processes, and the
    children its kernel process has reaped), and the host's CPU seconds ``busy`` (user, nice,
    system, irq, softirq) and ``steal`` (time the hypervisor gave this machine's CPUs to
    others), over ``ncores``.

    Why: navd's real-time tests run inside UML, on shared machines. A test that finds navd
    late must be able to tell a slow navd from a host that did not give UML the CPU: the
    figures here say how much of the host the boot had, and how much others took."""

    def __init__(self, pgid: int, path: Path, every: float = 0.5):
        self.pgid, self.path, self.every = pgid, path, every
        self.ncores = os.cpu_count() or 1
        self.tick = os.sysconf("SC_CLK_TCK")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "HostCpuSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _uml_cpu(self) -> tuple[float, dict[str, list[float]]]:
        """The group's CPU s, and per live process [utime s, stime s]: UML runs each guest
        address space in a host process of its own (the guest's user code natively, every
        system call and fault trapped to the kernel process, the group's leader)."""
        ticks = 0
        procs: dict[str, list[float]] = {}
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                f = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(f[2]) == self.pgid:  # pgrp; utime stime (+ cutime cstime of the kernel)
                ticks += int(f[11]) + int(f[12]) + (int(f[13]) + int(f[14]) if int(d) == self.pgid else 0)
                procs[d] = [int(f[11]) / self.tick, int(f[12]) / self.tick]
        return ticks / self.tick, procs

    def _host(self) -> tuple[float, float]:
        v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        # user nice system idle iowait irq softirq steal
        return (v[0] + v[1] + v[2] + v[5] + v[6]) / self.tick, (v[7] if len(v) > 7 else 0) / self.tick

    def _run(self) -> None:
        with open(self.path, "w") as out:
            while True:
                busy, steal = self._host()
                uml, procs = self._uml_cpu()
                out.write(json.dumps({"t": time.time(), "uml": uml, "busy": busy, "steal": steal,
                                      "ncores": self.ncores, "leader": self.pgid, "procs": procs}) + "\n")
                out.flush()
                if self._stop.wait(self.every):
                    break


def _samples(path: Path) -> list[dict]:
    """The lines of a :class:`HostCpuSampler` file."""
    return [json.loads(s) for s in Path(path).read_text().splitlines() if s.strip()]


def host_cpu_share(path: Path, t0: float, t1: float) -> dict[str, float]:
    """From a :class:`HostCpuSampler` file, the mean over host wall times ``t0``..``t1`` (s),
    in cores: ``uml`` (the boot's use), ``others`` (every other process of the host), ``steal``
    (the hypervisor's), and ``free_for_uml`` (``ncores`` less others and steal: what UML could
    have had)."""
    import numpy as np

    rows = _samples(path)
    if len(rows) < 2 or t1 <= t0:
        raise ValueError(f"{path}: no samples over {t0:.1f}..{t1:.1f}")
    t = np.array([r["t"] for r in rows])

    def rate(key: str) -> float:
        v = np.array([r[key] for r in rows])
        return float((np.interp(t1, t, v) - np.interp(t0, t, v)) / (t1 - t0))

    uml, busy, steal = rate("uml"), rate("busy"), rate("steal")
    others = max(0.0, busy - uml)
    ncores = rows[0]["ncores"]
    return {"uml": uml, "others": others, "steal": steal, "ncores": ncores,
            "free_for_uml": ncores - others - steal}


def busiest_guest_process(path: Path, t0: float, t1: float, born_before: float | None = None
                          ) -> dict[str, float] | None:
    """From a :class:`HostCpuSampler` file, over host wall times ``t0``..``t1`` (s): the host
    process of the guest (not UML's kernel process) that was there at ``born_before`` (default
    ``t0``), lived through the span (its first and last samples) and ran the most user code,
    as ``{"pid", "user", "system"}`` in cores; None if none did.

    Its user time is the guest program's own work, counted by the host as for any program:
    UML traps its system calls and faults to the kernel process, so they are not in it (the
    process's ``system`` is the host's ptrace stops and fault delivery for it, UML's cost)."""
    rows = _samples(path)
    # the samples just inside the span: a process stopped right at t1 (navd, once the play is
    # over) has no sample after it
    inside = [r for r in rows if t0 <= r["t"] <= t1]
    born = [r for r in rows if r["t"] <= (t0 if born_before is None else born_before)]
    if len(inside) < 2 or not born or "procs" not in rows[0]:
        return None
    a, b, old = inside[0], inside[-1], born[-1]["procs"]
    span = b["t"] - a["t"]
    best = None
    for pid, (u1, s1) in b["procs"].items():
        if pid == str(b.get("leader")) or pid not in a["procs"] or pid not in old:
            continue
        u0, s0 = a["procs"][pid]
        cand = {"pid": int(pid), "user": (u1 - u0) / span, "system": (s1 - s0) / span}
        if best is None or cand["user"] > best["user"]:
            best = cand
    return best


def _kill_group(proc: subprocess.Popen, only_leftovers: bool = False) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    if not only_leftovers:
        proc.wait()


def _read_float(path: Path) -> float | None:
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return None


def run_in_uml(script: str, *, outdir: Path, timeout: float = 300, mem: str = "1G",
               vcan: tuple[str, ...] = ("vcan0",), env: dict[str, str] | None = None,
               cwd: Path | None = None, extra_modules: tuple[str, ...] = (),
               writable: tuple[Path, ...] = (), kernel: str | None = None) -> UmlResult:
    """Run ``script`` (POSIX sh) as root inside a fresh UML kernel with real SocketCAN.

    ``outdir`` (host folder, created) is writable inside, at the same path (with the folders
    of ``writable``, the only host paths that are); the script writes its results there. ``vcan`` names the vcan interfaces made and raised
    before the script starts (``("vcan0", "vcan1")`` for two). ``env`` adds exported variables;
    HOME=/tmp/home (tmpfs), TMPDIR=/tmp, PATH starts with the running Python's bin folder and the
    repo's ``.venv/bin``, and NAVD_IN_UML=1. ``cwd`` defaults to ``outdir``. ``extra_modules``
    are more ``.ko`` paths relative to the modules' ``kernel/`` folder (e.g.
    ``"net/can/can-gw.ko"``). ``writable`` are more host folders (created) mounted writable at
    their own paths, e.g. a cache that outlives the boot. ``timeout`` is in seconds, host wall
    clock, boot included. ``kernel``: the ``linux.uml`` to boot (default :func:`uml_kernel`).

    Returns the script's status and output; does not raise on a non-zero status (call
    ``.check()``). Raises UmlTimeout / UmlBootError with the console tail.
    """
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    for name in ("uml-status", "uml-status.tmp", "uml-t-init", "uml-t-script", "uml-t-end",
                 "uml-stdout.txt", "uml-stderr.txt"):
        (outdir / name).unlink(missing_ok=True)
    for name in vcan:
        if not name.isidentifier() and not name.replace("-", "_").isidentifier():
            raise ValueError(f"bad interface name {name!r}")
    shared = []
    for d in writable:
        d = Path(d).resolve()
        d.mkdir(parents=True, exist_ok=True)  # the root is read-only inside: it must exist here
        shared.append(str(d))
    q = shlex.quote
    kernel, modules = kernel_and_modules(kernel)
    init_text = render_template("init_plain.sh.in", {
        "MODULES": q(str(modules)),
        "OUTDIR": q(str(outdir)),
        "WRITABLE": " ".join(q(d) for d in shared),
        "VCAN": " ".join(q(n) for n in vcan),
        "EXTRA_MODULES": " ".join(q(m) for m in extra_modules),
        "PATH": q(default_path()),
        "ENV": env_lines(env),
        "CWD": q(str(Path(cwd).resolve() if cwd else outdir)),
    })
    init = outdir / "uml-init.sh"
    init.write_text(init_text)
    init.chmod(0o755)
    (outdir / "uml-script.sh").write_text(script)
    t_host0 = time.time()
    elapsed, console = boot(init, outdir=outdir, timeout=timeout, mem=mem,
                            status_file=outdir / "uml-status", kernel=kernel)
    return UmlResult.from_outdir(outdir, console=console, t_host0=t_host0, elapsed=elapsed)


#: what the warm-up boot runs, twice, in fresh processes: the daemon's own warm-up (every kernel
#: ``navd run`` calls before its first frame), timed, with numba's own count of the backend's
#: kernels it loaded from the cache (hits) and compiled (misses); argv: the config, the JSON
#: file to append to
_WARM_SCRIPT = """\
import dataclasses, json, sys, time
t0 = time.monotonic()
from navd.config import load_config
from navd.app.daemon import warm_up_estimator
from navd.estimator.backends.select import numba_kernels
t1 = time.monotonic()
backend = numba_kernels()
warm_up_estimator(load_config(sys.argv[1]))
t2 = time.monotonic()
hits = misses = 0
for field in dataclasses.fields(backend) if backend else ():
    stats = getattr(getattr(backend, field.name), "stats", None)
    if stats is not None:
        hits += sum(stats.cache_hits.values())
        misses += sum(stats.cache_misses.values())
with open(sys.argv[2], "a") as f:
    f.write(json.dumps({"backend": backend.name if backend else "numpy", "import_s": t1 - t0,
                        "kernels_s": t2 - t1, "cache_hits": hits, "cache_misses": misses}) + "\\n")
"""


def warm_numba_cache(cache: Path, *, outdir: Path, config: Path = REPO / "config" / "navd.yaml",
                     timeout: float = 600) -> list[dict]:
    """Fill ``cache`` (a host folder, used as ``NUMBA_CACHE_DIR``) with navd's compiled kernels
    as seen from inside UML, so that a later boot's ``navd run`` loads them instead of compiling.

    Why a cache of its own: inside UML the host's files are seen through hostfs, which in
    Debian 12's UML (6.1) gives modification times in whole seconds, and numba's cache index is
    keyed on the source file's modification time, so the host's ``__pycache__`` never matches
    inside (the 7.x kernel of ``harness.umlfetch`` shows them whole; one cache serves both); and the root is
    read-only, so what navd compiled inside was lost at halt. Every boot's navd compiled all its
    kernels before it opened its socket: 74 and 86 s measured on this project's host, past the
    e2e driver's 90 s on CI's.

    ``config``: the navd config the warm-up loads (the kernels are the same for any car).
    One boot runs the daemon's warm-up twice, each in a fresh Python: the first compiles (or
    finds the cache already filled), the second must load from the cache. Returns the two runs'
    timings and numba's cache counts; raises AssertionError when the boot fails or the second
    run compiled any kernel (numba's own count, not a time: a starved host makes a load from the
    cache as slow as a compile on a quiet one)."""
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "warm.py").write_text(_WARM_SCRIPT)
    times = outdir / "warm.jsonl"
    times.unlink(missing_ok=True)
    py, cfg = shlex.quote(sys.executable), shlex.quote(str(Path(config).resolve()))
    line = f"{py} {shlex.quote(str(outdir / 'warm.py'))} {cfg} {shlex.quote(str(times))}\n"
    r = run_in_uml("set -e\n" + line + line, outdir=outdir, timeout=timeout, vcan=(),
                   **with_numba_cache(cache))
    r.check()
    runs = [json.loads(s) for s in times.read_text().splitlines()]
    second = runs[1]
    if second["backend"] != "numpy" and (second["cache_misses"] > 0 or second["cache_hits"] == 0):
        raise AssertionError(
            f"navd's numba cache in {cache} was not used inside UML: the second warm-up compiled "
            f"{second['cache_misses']} kernels and loaded {second['cache_hits']} "
            f"({runs[0]['kernels_s']:.1f} s, then {second['kernels_s']:.1f} s; see {times})")
    return runs


def with_numba_cache(cache: Path, env: dict[str, str] | None = None,
                     writable: tuple[Path, ...] = ()) -> dict:
    """:func:`run_in_uml` keyword arguments that make ``cache`` (a host folder) numba's cache
    inside the boot (``NUMBA_CACHE_DIR``, mounted writable), besides ``env`` and ``writable``."""
    cache = Path(cache).resolve()
    return {"env": {"NUMBA_CACHE_DIR": str(cache), **(env or {})}, "writable": (cache, *writable)}


#: navd's switches that a benchmark run on the host hands on to navd in its UML boot
HOST_KNOBS = ("NAVD_NO_MMSG",)


def host_knobs() -> dict[str, str]:
    """Those of :data:`HOST_KNOBS` set in this process's environment (for ``run_in_uml``'s env):
    ``NAVD_NO_MMSG=1 python benchmarks/bench_busload.py`` runs navd in UML without batching."""
    return {k: os.environ[k] for k in HOST_KNOBS if k in os.environ}


def user_numba_cache() -> Path:
    """A numba cache for UML boots kept across runs (the benchmarks'):
    ``$XDG_CACHE_HOME/navd/uml-numba``, ``~/.cache`` when unset. numba checks each entry
    against its source, so a stale one is recompiled, never used."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "navd" / "uml-numba"
