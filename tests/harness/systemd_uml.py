"""Boot a real systemd as PID 1 inside User-Mode Linux, install units, run a test, power off.

The root is a throwaway copy-on-write overlay (the host's / read-only below, tmpfs above): units
installed and files written inside vanish with the run, except in ``outdir`` (a host folder
mounted writable at its own path). CAN modules are loaded and the vcan interfaces made before
systemd starts, so every unit sees ``vcan0`` up. The test script runs from the oneshot unit
``navd-harness-test.service`` ordered after multi-user.target; its exit status goes to
``outdir/uml-status`` and the unit then runs ``systemctl poweroff``.

Recipe and first measurements: ``shared/design/vcan-uml.md``.
"""

from __future__ import annotations

import re
import shlex
import time
from pathlib import Path

from .uml import UmlResult, boot, default_path, kernel_and_modules, render_template

TEST_UNIT = "navd-harness-test.service"

#: units masked in the throwaway root: they need hardware, network or time UML lacks and only
#: lengthen the boot (each one would wait or fail)
MASKED = (
    "getty@tty1.service", "serial-getty@ttyS0.service", "console-getty.service",
    "systemd-timesyncd.service", "apt-daily.timer", "apt-daily-upgrade.timer",
    "man-db.timer", "e2scrub_all.timer", "fstrim.timer", "logrotate.timer",
    "systemd-networkd-wait-online.service", "systemd-firstboot.service",
    "systemd-remount-fs.service", "gpsd.socket", "gpsd.service", "uml-utilities.service",
)

_UNIT_NAME = re.compile(r"^[A-Za-z0-9:_.@\\-]+\.(service|socket|target|timer|path|mount|netdev"
                        r"|network|conf)$")


def _test_unit(outdir: Path, env: dict[str, str]) -> str:
    o = str(outdir)
    env_lines = "\n".join(f'Environment="{k}={v}"' for k, v in env.items())
    return f"""[Unit]
Description=navd harness: run the test script, record its status, power off
After=multi-user.target

[Service]
Type=oneshot
WorkingDirectory={o}
{env_lines}
ExecStart=/bin/sh {o}/uml-runner.sh
ExecStopPost=/bin/systemctl poweroff --no-block
TimeoutStartSec=infinity

[Install]
WantedBy=multi-user.target
"""


def _runner(outdir: Path) -> str:
    o = shlex.quote(str(outdir))
    return f"""#!/bin/sh
date +%s.%N > {o}/uml-t-script
mkdir -p "$HOME"
/bin/sh {o}/uml-script.sh > {o}/uml-stdout.txt 2> {o}/uml-stderr.txt < /dev/null
echo $? > {o}/uml-status.tmp
date +%s.%N > {o}/uml-t-end
mv {o}/uml-status.tmp {o}/uml-status
sync
"""


def run_systemd_uml(units: dict[str, str], enable: list[str], test_script: str, outdir: Path,
                    timeout: float = 300, *, mem: str = "1G", vcan: tuple[str, ...] = ("vcan0",),
                    env: dict[str, str] | None = None, mask: tuple[str, ...] = MASKED,
                    extra_modules: tuple[str, ...] = ()) -> UmlResult:
    """Boot systemd in UML with ``units`` (file name -> unit text) installed in
    /etc/systemd/system and ``enable`` enabled (by their [Install] sections, ``systemctl
    --root``), then run ``test_script`` (POSIX sh, as root, cwd ``outdir``) once
    multi-user.target is reached, and power off.

    ``outdir`` must be a path without whitespace or quotes (it appears in unit files).
    ``timeout`` (s, host wall clock) covers boot to halt. The test script's environment:
    PATH (the running Python's bin, the repo's .venv/bin, system), HOME=/tmp/home, LANG,
    NAVD_IN_UML=1, plus ``env``. ``boot_s`` in the result is host start to the script's first
    line, so it includes systemd's whole boot; ``elapsed_s`` is host start to halt.
    """
    outdir = Path(outdir).resolve()
    if re.search(r"[\s'\"\\$%]", str(outdir)):
        raise ValueError(f"outdir {outdir} has characters unit files cannot carry")
    for name in [*units, *enable]:
        if not _UNIT_NAME.match(name):
            raise ValueError(f"bad unit file name {name!r}")
    if TEST_UNIT in units:
        raise ValueError(f"{TEST_UNIT} is the harness's own unit")
    outdir.mkdir(parents=True, exist_ok=True)
    for name in ("uml-status", "uml-status.tmp", "uml-t-init", "uml-t-script", "uml-t-end",
                 "uml-stdout.txt", "uml-stderr.txt"):
        (outdir / name).unlink(missing_ok=True)
    unit_dir = outdir / "uml-units"
    if unit_dir.exists():
        for old in unit_dir.iterdir():
            old.unlink()
    unit_dir.mkdir(exist_ok=True)
    for name, text in units.items():
        (unit_dir / name).write_text(text)
    full_env = {"PATH": default_path(), "HOME": "/tmp/home", "LANG": "C.UTF-8",
                "PYTHONDONTWRITEBYTECODE": "1", "NAVD_IN_UML": "1", **(env or {})}
    for k, v in full_env.items():
        if not k.isidentifier() or re.search(r"[\"\\\n%]", v):
            raise ValueError(f"environment {k}={v!r} cannot go into a unit file")
    (unit_dir / TEST_UNIT).write_text(_test_unit(outdir, full_env))
    (outdir / "uml-runner.sh").write_text(_runner(outdir))
    (outdir / "uml-script.sh").write_text(test_script)
    q = shlex.quote
    kernel, modules = kernel_and_modules()
    init_text = render_template("init_systemd.sh.in", {
        "MODULES": q(str(modules)),
        "OUTDIR": q(str(outdir)),
        "VCAN": " ".join(q(n) for n in vcan),
        "EXTRA_MODULES": " ".join(q(m) for m in extra_modules),
        "ENABLE": " ".join(q(n) for n in [*enable, TEST_UNIT]),
        "MASK": " ".join(q(n) for n in mask) or "navd-harness-none.service",
    })
    init = outdir / "uml-init.sh"
    init.write_text(init_text)
    init.chmod(0o755)
    t_host0 = time.time()
    elapsed, console = boot(init, outdir=outdir, timeout=timeout, mem=mem,
                            status_file=outdir / "uml-status",
                            extra_args=("systemd.journald.forward_to_console=1",), kernel=kernel)
    return UmlResult.from_outdir(outdir, console=console, t_host0=t_host0, elapsed=elapsed)
