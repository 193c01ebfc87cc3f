"""``navd install-service``: install navd as a systemd service (unit, networkd file, config).

What it writes, under ``--root`` (default ``/``; a folder for images and tests):

* ``etc/systemd/system/navd.service`` from ``systemd/navd.service``, with ``ExecStart=`` naming
  the navd this command runs from (the ``navd`` script beside ``sys.executable``, else
  ``sys.executable -m navd``) and the CAN interface (``--channel``) in ``BindsTo=``/``After=``
  and ``--channel``. When that Python lives under a home directory (``/root``, ``/home``), which
  ``ProtectHome=yes`` would hide, the unit gets ``ProtectHome=tmpfs`` and
  ``BindReadOnlyPaths=`` of exactly those folders instead. Always rewritten: local changes
  belong in a drop-in (``systemctl edit navd``).
* ``etc/systemd/network/80-navd-IFACE.network`` (systemd-networkd: the interface up at
  ``--bitrate`` with restart after bus-off); kept if present. ``--no-network`` skips it (vcan,
  or an interface brought up otherwise).
* ``etc/navd/navd.yaml`` (from ``--config FILE``, default the shipped ``config/navd.yaml``),
  the car profiles in ``etc/navd/cars/`` and their DBCs in ``etc/navd/dbc/``: written only if
  absent, never overwritten. The shipped config's relative paths are rewritten for that layout
  and its ``can.channel`` set to ``--channel``; the result is loaded with ``load_config`` before
  the command succeeds.

Then it prints the ``systemctl`` commands to run; ``--enable`` runs them (only with root ``/``).
Exit status 0, or ``error: ...`` with navd's status (78 for a config that does not load).
"""

from __future__ import annotations

import argparse
import os
import re
import stat
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from navd.errors import ConfigError, NavdError  # noqa: F401 (ConfigError: part of this module's API)

#: the source tree's root (an editable install or a checkout): systemd/, config/, dbc/
SOURCE_ROOT = Path(__file__).resolve().parents[2]
SYSTEMD_DIR = SOURCE_ROOT / "systemd"
CONFIG_DIR = SOURCE_ROOT / "config"
DBC_SOURCE_DIR = SOURCE_ROOT / "dbc"

UNIT_NAME = "navd.service"
#: the interface and executable the shipped unit names; rendering replaces them
SHIPPED_CHANNEL = "can0"
SHIPPED_EXEC = "/usr/local/bin/navd"
#: folders ProtectHome=yes makes inaccessible
HOME_DIRS = (Path("/root"), Path("/home"), Path("/run/user"))
#: folders PrivateTmp=yes replaces with empty ones
TMP_DIRS = (Path("/tmp"), Path("/var/tmp"))

_IFACE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")  # IFNAMSIZ - 1, no '/' or spaces
_SAFE_PATH = re.compile(r"^/[A-Za-z0-9_./+@:-]*$")  # nothing systemd would expand or split


@dataclass
class InstallResult:
    """The files written and the files kept (already present), as paths under the root."""

    written: list[Path] = field(default_factory=list)
    kept: list[Path] = field(default_factory=list)
    exec_start: str = ""
    commands: list[list[str]] = field(default_factory=list)


def exec_command(python: str | None = None) -> list[str]:
    """The absolute command that starts this navd: the ``navd`` console script beside the
    interpreter (``<venv>/bin/navd``) when there is one, else ``[python, "-m", "navd"]``.
    The interpreter path is kept as given, not resolved: a venv's ``bin/python`` symlink is
    what makes the venv active."""
    py = Path(python or sys.executable)
    if not py.is_absolute():
        raise NavdError(f"the Python executable {py} is not an absolute path")
    script = py.parent / "navd"
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [str(py), "-m", "navd"]


def _hidden_paths(roots: tuple[Path, ...], python: str | None) -> list[Path]:
    py = Path(python or sys.executable)
    candidates = [Path(sys.prefix), Path(sys.base_prefix), Path(os.path.realpath(py)).parent.parent,
                  SOURCE_ROOT]
    found: list[Path] = []
    for c in candidates:
        c = Path(os.path.realpath(c)) if c.exists() else c
        if any(c == h or h in c.parents for h in roots) and c not in roots:
            if not any(f == c or f in c.parents for f in found):
                found = [f for f in found if c not in f.parents] + [c]
    return found


def home_paths(python: str | None = None) -> list[Path]:
    """The folders under a home directory that this navd's Python needs at run time (the venv,
    the base interpreter, an editable source tree), outermost first, no duplicates."""
    return _hidden_paths(HOME_DIRS, python)


def tmp_paths(python: str | None = None) -> list[Path]:
    """The same under /tmp or /var/tmp, which PrivateTmp=yes hides (a checkout in /tmp)."""
    return _hidden_paths(TMP_DIRS, python)


def unreachable_dirs(paths: list[Path], binds: list[Path]) -> list[tuple[Path, int]]:
    """The folders on the way to ``paths`` that the unit's DynamicUser, neither their owner
    nor in their group, cannot enter (no o+x), with their modes. A checkout or venv in a 0700
    folder (``mktemp -d`` makes one) fails only when systemd starts navd, as "Permission
    denied" (status 203/EXEC). Above a bind point (``binds``) the service sees the fresh
    folders of ProtectHome=tmpfs or PrivateTmp, so the walk up stops there."""
    bad: list[tuple[Path, int]] = []
    for p in paths:
        d = Path(p) if Path(p).is_dir() else Path(p).parent
        while True:
            try:
                mode = d.stat().st_mode
            except OSError:
                break
            if not mode & stat.S_IXOTH and all(d != b for b, _ in bad):
                bad.append((d, stat.S_IMODE(mode)))
            if d in binds or d == d.parent:
                break
            d = d.parent
    return bad


def render_unit(text: str, *, exec_argv: list[str], channel: str,
                home_binds: list[Path] = (), tmp_binds: list[Path] = ()) -> str:
    """The shipped unit ``text`` with ``exec_argv`` in place of the shipped navd path and
    ``channel`` in place of can0 (device unit and ``--channel``). Raises NavdError for an
    interface name or path that systemd would split or expand."""
    if not _IFACE.match(channel):
        raise NavdError(f"CAN interface name {channel!r} is not a valid interface name")
    for p in [*exec_argv[:1], *map(str, home_binds), *map(str, tmp_binds)]:
        if not _SAFE_PATH.match(p):
            raise NavdError(f"path {p!r} has characters a unit file cannot carry unquoted")
    lines = []
    seen_exec = False
    for line in text.splitlines():
        if line.startswith("ExecStart="):
            if SHIPPED_EXEC not in line:
                raise NavdError(f"{UNIT_NAME}: ExecStart= does not name {SHIPPED_EXEC}")
            line = line.replace(SHIPPED_EXEC, " ".join(exec_argv), 1)
            line = line.replace(f"--channel {SHIPPED_CHANNEL}", f"--channel {channel}")
            seen_exec = True
        elif line.startswith(("BindsTo=", "After=")):
            line = line.replace(f"sys-subsystem-net-devices-{SHIPPED_CHANNEL}.device",
                                f"sys-subsystem-net-devices-{channel}.device")
        elif line == "ProtectHome=yes" and home_binds:
            # the interpreter lives in a home directory: show only those folders, read-only
            lines.append("# navd's Python lives under a home directory (navd install-service)")
            lines.append("ProtectHome=tmpfs")
            line = "BindReadOnlyPaths=" + " ".join(str(p) for p in home_binds)
        elif line == "PrivateTmp=yes" and tmp_binds:
            # the interpreter lives under /tmp: keep the private /tmp, bind just those folders in
            lines.append(line)
            lines.append("# navd's Python lives under /tmp or /var/tmp (navd install-service)")
            line = "BindReadOnlyPaths=" + " ".join(str(p) for p in tmp_binds)
        lines.append(line)
    if not seen_exec:
        raise NavdError(f"{UNIT_NAME}: no ExecStart= line")
    return "\n".join(lines) + "\n"


def render_network(text: str, *, channel: str, bitrate: int | None) -> str:
    """The shipped networkd file with ``channel`` in ``[Match] Name=`` and ``bitrate`` (bit/s)
    in ``BitRate=`` (None keeps the shipped value)."""
    if not _IFACE.match(channel):
        raise NavdError(f"CAN interface name {channel!r} is not a valid interface name")
    out = []
    for line in text.splitlines():
        if line.startswith("Name="):
            line = f"Name={channel}"
        elif line.startswith("BitRate=") and bitrate is not None:
            if bitrate <= 0 or bitrate > 1_000_000:
                raise NavdError(f"--bitrate {bitrate}: a classic CAN bitrate is 1..1000000 bit/s")
            line = f"BitRate={bitrate}"
        elif line.startswith("#"):
            line = line.replace(SHIPPED_CHANNEL, channel)
        out.append(line)
    return "\n".join(out) + "\n"


def _shipped(path: Path) -> str:
    try:
        return path.read_text()
    except OSError as exc:
        raise NavdError(f"{path}: cannot read the shipped file ({exc.strerror}); "
                        "install-service needs navd's source tree (systemd/, config/, dbc/)") from None


def _write(path: Path, text: str, result: InstallResult, *, keep: bool, mode: int = 0o644) -> None:
    if keep and path.exists():
        result.kept.append(path)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".navd-tmp")
    tmp.write_text(text)
    tmp.chmod(mode)
    os.replace(tmp, path)
    result.written.append(path)


def _shipped_config(channel: str) -> str:
    """config/navd.yaml for the /etc/navd layout: car profiles in cars/, can.channel set."""
    text = _shipped(CONFIG_DIR / "navd.yaml")
    text, n = re.subn(r"^car: examples/", "car: cars/", text, flags=re.M)
    if n != 1:
        raise NavdError(f"{CONFIG_DIR / 'navd.yaml'}: expected one 'car: examples/...' line")
    text, n = re.subn(r"^(\s+channel:\s*)\S+", rf"\g<1>{channel}", text, count=1, flags=re.M)
    if n != 1:
        raise NavdError(f"{CONFIG_DIR / 'navd.yaml'}: no can.channel line")
    return text


def install(root: Path = Path("/"), *, channel: str = SHIPPED_CHANNEL, bitrate: int | None = None,
            config: Path | None = None, network: bool = True, python: str | None = None) -> InstallResult:
    """Write the unit, the networkd file and the config under ``root`` (see the module
    docstring) and return what was written and kept. The config at ``root/etc/navd/navd.yaml``
    is loaded at the end; a ConfigError names it."""
    from navd.config import load_config

    root = Path(root)
    result = InstallResult()
    argv = exec_command(python)
    homes, tmps = home_paths(python), tmp_paths(python)
    needed = [Path(argv[0]), Path(os.path.realpath(python or sys.executable)), SOURCE_ROOT / "navd"]
    closed = unreachable_dirs(needed, homes + tmps)
    if closed:
        raise NavdError("the service's user cannot reach navd: " + ", ".join(
            f"{d} is mode {m:04o}" for d, m in closed) + " (it needs o+x: chmod o+x FOLDER, or "
            "install navd elsewhere)")
    unit = render_unit(_shipped(SYSTEMD_DIR / UNIT_NAME), exec_argv=argv, channel=channel,
                       home_binds=homes, tmp_binds=tmps)
    result.exec_start = next(l for l in unit.splitlines() if l.startswith("ExecStart="))
    _write(root / "etc/systemd/system" / UNIT_NAME, unit, result, keep=False)
    if network:
        net = render_network(_shipped(SYSTEMD_DIR / f"80-navd-{SHIPPED_CHANNEL}.network"),
                             channel=channel, bitrate=bitrate)
        _write(root / f"etc/systemd/network/80-navd-{channel}.network", net, result, keep=True)

    etc = root / "etc/navd"
    if config is not None:
        _write(etc / "navd.yaml", _shipped(Path(config)), result, keep=True)
    else:
        _write(etc / "navd.yaml", _shipped_config(channel), result, keep=True)
        for car in sorted((CONFIG_DIR / "examples").glob("*.yaml")):
            # the profiles name their DBC relative to config/examples/: ../../dbc/X -> ../dbc/X
            text = re.sub(r"^(\s*dbc:\s*)\.\./\.\./dbc/", r"\g<1>../dbc/", _shipped(car), flags=re.M)
            _write(etc / "cars" / car.name, text, result, keep=True)
        for dbc in sorted(DBC_SOURCE_DIR.glob("*.dbc")):
            _write(etc / "dbc" / dbc.name, _shipped(dbc), result, keep=True)
        lic = DBC_SOURCE_DIR / "LICENSE-opendbc"
        if lic.exists():
            _write(etc / "dbc" / lic.name, _shipped(lic), result, keep=True)
    load_config(etc / "navd.yaml")  # raises ConfigError naming the file and key

    result.commands = [["systemctl", "daemon-reload"]]
    if network:
        result.commands.append(["systemctl", "enable", "--now", "systemd-networkd.service"])
    result.commands.append(["systemctl", "enable", "--now", UNIT_NAME])
    return result


def _run(args: argparse.Namespace) -> int:
    root = Path(args.root)
    if args.enable and root.resolve() != Path("/"):
        raise NavdError(f"--enable runs systemctl on this machine: not with --root {root}")
    result = install(root, channel=args.channel, bitrate=args.bitrate,
                     config=Path(args.config) if args.config else None, network=not args.no_network)
    for p in result.written:
        print(f"wrote {p}")
    for p in result.kept:
        print(f"kept  {p} (already there; not overwritten)")
    print(result.exec_start)
    from navd.estimator.backends import compiled

    # under the unit's MemoryDenyWriteExecute=yes there is no JIT: the estimator runs on the
    # kernels built ahead of time, else on numpy at about five times the CPU
    if compiled.load() is not None:
        print("estimator: the kernels navd build-kernels compiled (numba's code, no JIT)")
    else:
        print("estimator: numpy (no JIT under MemoryDenyWriteExecute=yes); for numba's speed run "
              "'navd build-kernels' first (needs navd[fast] and a C compiler)")
    if args.enable:
        for cmd in result.commands:
            print("+ " + " ".join(cmd))
            done = subprocess.run(cmd)
            if done.returncode != 0:
                raise NavdError(f"{' '.join(cmd)} exited {done.returncode}")
    else:
        print("now run (as root):")
        for cmd in result.commands:
            print("    " + " ".join(cmd))
    return 0


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "install-service",
        help="install navd's systemd unit, networkd file and /etc/navd/navd.yaml",
        description=("Install navd.service (ExecStart= this navd), the systemd-networkd file for "
                     "the CAN interface and /etc/navd/navd.yaml (never overwritten); print the "
                     "systemctl commands, or run them with --enable."),
    )
    parser.add_argument("--root", default="/", metavar="DIR",
                        help="install under DIR instead of / (images, tests); default /")
    parser.add_argument("--channel", default=SHIPPED_CHANNEL, metavar="IFACE",
                        help="CAN interface navd binds to; default can0")
    parser.add_argument("--bitrate", type=int, default=None, metavar="BIT/S",
                        help="bus bitrate for the networkd file; default 500000")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="install FILE as /etc/navd/navd.yaml (default: the shipped config)")
    parser.add_argument("--no-network", action="store_true",
                        help="do not write the systemd-networkd file")
    parser.add_argument("--enable", action="store_true",
                        help="run systemctl daemon-reload and enable --now (root / only)")
    parser.set_defaults(func=_run)
