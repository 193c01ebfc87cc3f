"""Choose the User-Mode Linux kernel for this host; fetch a newer one where Debian's cannot boot.

    cd tests && python -m harness.umlfetch [--force]      (``./dev setup`` runs it)

Debian 12's user-mode-linux (6.1) cannot boot on a host whose CPU keeps more register state
than x87, SSE and AVX (AVX-512, AMX: Intel Xeons since Skylake-SP). To restore a process's
FP registers it hands the host's ptrace a buffer of that fixed, smaller size; the host
refuses it (EFAULT) and init dies at its first instruction:

    userspace - ptrace set fp regs failed, errno = 14
    Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b

Newer UML kernels take the size from the host. Tried on such a host: Debian 13's 6.12 still
fails, Debian unstable's 7.2 boots. So this boots the system's kernel once, with the CAN modules
and a vcan0, as every test does. If that fails it downloads Debian unstable's user-mode-linux
and the C library it needs (glibc >= 2.38, where Debian 12 has 2.36) with ``apt-get download``.
apt works from a private state under ``.venv/uml``: the system's sources and installed packages
are not touched, and the archive's signatures are checked with the system's Debian keyring.
Both packages are unpacked into ``.venv/uml/root``, and the kernel's ELF interpreter and
library path are pointed at that C library (``patchelf``). The kernel is then booted the same
way, and its path written to ``.venv/uml/kernel``, which ``harness.uml.uml_kernel`` reads.

A stamp (``.venv/uml/stamp``) keyed on the CPU's flags, the host's kernel release and the
system's UML version skips all of this on the next run; ``--force`` ignores it.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from . import HarnessError, UmlBootError, UmlTimeout
from .uml import (UML_CHOICE, chosen_kernel, kernel_version, run_in_uml, system_kernel,
                  uml_unavailable_reason)

DIR = UML_CHOICE.parent
ROOT = DIR / "root"
STAMP = DIR / "stamp"
#: where the newer kernel comes from (environment overrides for a local mirror)
MIRROR = os.environ.get("NAVD_DEBIAN_MIRROR", "http://deb.debian.org/debian")
SUITE = os.environ.get("NAVD_UML_SUITE", "sid")
KEYRING = "/usr/share/keyrings/debian-archive-keyring.gpg"
PACKAGES = ("user-mode-linux", "libc6")
#: what the probe runs inside UML: vcan0 made by the init (so the CAN modules loaded) and up
PROBE = "ip -o link show vcan0 | grep -q ',UP' && cat /proc/version\n"


def say(msg: str) -> None:
    print(f"dev: UML: {msg}", flush=True)


def host_key(system: str) -> str:
    """What decides whether a kernel boots here: the CPU's features, the host's kernel, the
    system's UML, and where a newer one would come from."""
    try:
        flags = next((ln for ln in open("/proc/cpuinfo") if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    text = "\n".join((flags.strip(), platform.release(), system, kernel_version(system), MIRROR, SUITE))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _why(text: str) -> str:
    """The lines of a failed boot worth showing: ptrace failures and panics, else any failure,
    else its last line."""
    text_lines = [ln.strip() for ln in text.splitlines() if "[<" not in ln]  # no stack frames
    lines = [ln for ln in text_lines if re.search(r"ptrace.*failed|Kernel panic", ln)]
    if not lines:
        lines = [ln for ln in text_lines if re.search(r"failed|panic|not found|error", ln, re.IGNORECASE)]
    if not lines:
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()][-1:]
    return "; ".join(lines[:3])


def probe(kernel: str, outdir: Path) -> str | None:
    """None if ``kernel`` boots here with its CAN modules and raises vcan0; else why not."""
    missing = uml_unavailable_reason(kernel)  # its modules, the CAN ones among them; ip
    if missing:
        return missing
    try:
        r = run_in_uml(PROBE, outdir=outdir, timeout=180, mem="256M", kernel=kernel)
    except (UmlBootError, UmlTimeout) as e:
        console = outdir / "uml-console.log"  # the whole of it: the error holds only its tail
        return _why(console.read_text(errors="replace") if console.is_file() else str(e))
    if r.status != 0:
        return f"the probe exited {r.status} (no vcan0 up): {_why(r.stderr) or 'no output'}"
    return None


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL, **kw)
    if r.returncode != 0:
        raise HarnessError(f"{' '.join(cmd[:2])} ... exited {r.returncode}:\n{(r.stderr or r.stdout)[-2000:]}")
    return r


def fetch(work: Path) -> tuple[str, dict[str, str]]:
    """Download and unpack ``PACKAGES`` from ``SUITE`` into ``ROOT``; returns the kernel's path
    (its interpreter and library path set to the unpacked C library) and the packages' versions."""
    for tool, pkg in (("apt-get", "apt"), ("dpkg-deb", "dpkg"), ("patchelf", "patchelf")):
        if shutil.which(tool) is None:
            raise HarnessError(f"{tool} not found (apt-get install {pkg})")
    if not Path(KEYRING).is_file():
        raise HarnessError(f"{KEYRING} not found (apt-get install debian-archive-keyring)")
    arch = _run(["dpkg", "--print-architecture"]).stdout.strip()
    if arch != "amd64":
        raise HarnessError(f"Debian builds user-mode-linux for amd64 only; this host is {arch}")
    apt = work / "apt"
    for d in ("lists/partial", "cache/archives/partial", "debs"):
        (apt / d).mkdir(parents=True, exist_ok=True)
    sources = apt / "sources.list"
    sources.write_text(f"deb [signed-by={KEYRING}] {MIRROR} {SUITE} main\n")
    opts = ["-o", f"Dir::Etc::SourceList={sources}", "-o", "Dir::Etc::SourceParts=/nonexistent",
            "-o", "Dir::Etc::PreferencesParts=/nonexistent", "-o", f"Dir::State::Lists={apt / 'lists'}",
            "-o", f"Dir::Cache={apt / 'cache'}", "-o", "Acquire::Languages=none", "-o", "APT::Get::List-Cleanup=0"]
    if os.geteuid() == 0:
        opts += ["-o", "APT::Sandbox::User=root"]  # the private folders are root's own
    _run(["apt-get", *opts, "-qq", "update"], timeout=600)
    _run(["apt-get", *opts, "-qq", "download", *PACKAGES], cwd=apt / "debs", timeout=600)
    shutil.rmtree(ROOT, ignore_errors=True)
    ROOT.mkdir(parents=True)
    versions = {}
    for pkg in PACKAGES:
        debs = sorted((apt / "debs").glob(f"{pkg}_*.deb"))
        if len(debs) != 1:
            raise HarnessError(f"apt-get download {pkg} left {len(debs)} files in {apt / 'debs'}")
        versions[pkg] = _run(["dpkg-deb", "-f", str(debs[0]), "Version"]).stdout.strip()
        _run(["dpkg-deb", "-x", str(debs[0]), str(ROOT)])
    kernel = ROOT / "usr" / "bin" / "linux.uml"
    loaders = sorted(ROOT.glob("usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2"))
    if not kernel.is_file() or not loaders:
        raise HarnessError(f"{ROOT}: the packages did not hold usr/bin/linux.uml and the C library's loader")
    libdir = loaders[0].parent
    _run(["patchelf", "--set-interpreter", str(loaders[0]), "--set-rpath", str(libdir), str(kernel)])
    return str(kernel), versions


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m harness.umlfetch",
        description="Check that the system's User-Mode Linux kernel boots on this host with vcan; "
                    "where it does not (CPUs with AVX-512 or AMX), fetch Debian unstable's into .venv/uml "
                    "for the tests.")
    ap.add_argument("--force", action="store_true", help="probe (and fetch) again whatever the stamp says")
    a = ap.parse_args(argv)
    system = system_kernel()
    if system is None:
        say("no linux.uml on this machine (apt-get install user-mode-linux): nothing to choose")
        return 0
    key = host_key(system)
    if not a.force and STAMP.is_file():
        old_key, _, what = STAMP.read_text().strip().partition(" ")
        chosen = chosen_kernel() or system
        if old_key == key and os.access(chosen, os.X_OK):
            say(f"{what} (stamp: .venv/uml/stamp)")
            return 0
    DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="navd-uml-probe-") as tmp:
        why = probe(system, Path(tmp) / "system")
        sys_ver = kernel_version(system)
        if why is None:
            UML_CHOICE.unlink(missing_ok=True)
            shutil.rmtree(ROOT, ignore_errors=True)
            what = f"the system's {system} ({sys_ver}) boots here with vcan"
        else:
            say(f"the system's {system} ({sys_ver}) does not boot on this host: {why}")
            say(f"fetching Debian {SUITE}'s {' and '.join(PACKAGES)} into .venv/uml (about 40 MB)")
            try:
                kernel, versions = fetch(Path(tmp))
            except (HarnessError, subprocess.TimeoutExpired) as e:
                print(f"dev: error: UML: fetching a newer kernel failed: {e}", file=sys.stderr)
                return 1
            why = probe(kernel, Path(tmp) / "fetched")
            if why is not None:
                print(f"dev: error: UML: {kernel} ({kernel_version(kernel)}) does not boot here either: {why}",
                      file=sys.stderr)
                return 1
            UML_CHOICE.write_text(kernel + "\n")
            pkgs = ", ".join(f"{p} {v}" for p, v in versions.items())
            what = (f"{kernel} ({kernel_version(kernel)}; Debian {SUITE}: {pkgs}) boots here with vcan, "
                    f"where the system's {sys_ver} does not")
    STAMP.write_text(f"{key} {what}\n")
    say(what)
    return 0


if __name__ == "__main__":
    sys.exit(main())
