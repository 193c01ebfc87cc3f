"""navd.service and navd install-service, checked offline by systemd's own tools.

``systemd-analyze security --offline=true`` scores the shipped and the rendered unit (overall
exposure at most 1.5), ``systemd-analyze verify`` prints nothing for the rendered unit (its
ExecStart= must exist, so it is rendered first), and the installed tree loads with
``load_config``. The unit under a real systemd: ``tests/test_systemd_uml.py``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import need_or_skip
from navd.commands import install_service as inst
from navd.config import load_config

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "systemd" / "navd.service"
MAX_EXPOSURE = 1.5


@pytest.fixture(scope="module")
def analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        need_or_skip("systemd-analyze not installed (Debian package systemd)")
    return path


def unit_settings(text: str) -> dict[str, list[str]]:
    """key -> every value it is given (systemd lets some keys repeat)."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


def exposure(analyze: str, unit: Path) -> float:
    done = subprocess.run([analyze, "security", "--offline=true", "--no-pager", str(unit)],
                          capture_output=True, text=True, timeout=60)
    last = done.stdout.strip().splitlines()[-1]
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", last)
    assert m, f"no exposure line in: {last!r}\n{done.stderr}"
    return float(m.group(1))


@pytest.fixture
def installed(tmp_path) -> tuple[Path, inst.InstallResult]:
    root = tmp_path / "root"
    return root, inst.install(root, channel="vcan0", bitrate=250000)


def test_shipped_unit_exposure_at_most_1_5(analyze):
    score = exposure(analyze, SHIPPED)
    print(f"systemd-analyze security, shipped navd.service: {score}")
    assert score <= MAX_EXPOSURE


def test_rendered_unit_exposure_and_verify_clean(analyze, installed):
    root, _ = installed
    unit = root / "etc/systemd/system/navd.service"
    score = exposure(analyze, unit)
    print(f"systemd-analyze security, rendered navd.service: {score}")
    assert score <= MAX_EXPOSURE
    done = subprocess.run([analyze, "verify", "--no-pager", str(unit)], capture_output=True,
                          text=True, timeout=60, cwd=root)
    assert done.returncode == 0 and done.stdout == "" and done.stderr == "", done.stderr


def test_unit_settings_the_issue_asks_for():
    s = unit_settings(SHIPPED.read_text())
    one = {k: v[-1] for k, v in s.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert one["Restart"] == "on-failure" and int(one["StartLimitBurst"]) >= 1
    assert float(one["WatchdogSec"]) > 0
    assert one["BindsTo"] == "sys-subsystem-net-devices-can0.device"
    after = " ".join(s["After"]).split()
    assert "sys-subsystem-net-devices-can0.device" in after and "gpsd.service" in after
    assert one["DynamicUser"] == "yes" and one["CapabilityBoundingSet"] == ""
    assert one["AmbientCapabilities"] == "" and one["NoNewPrivileges"] == "yes"
    assert one["ProtectSystem"] == "strict" and one["ProtectHome"] == "yes"
    assert (one["StateDirectory"], one["LogsDirectory"]) == ("navd", "navd")
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_CAN", "AF_UNIX", "AF_INET", "AF_INET6"}
    assert one["IPAddressDeny"] == "any" and one["IPAddressAllow"] == "localhost"
    assert s["SystemCallFilter"][0] == "@system-service"
    assert "PrivateNetwork" not in s  # it would hide can0
    # numba cannot even be imported under MemoryDenyWriteExecute (measured in UML): navd run
    # imports none of it (test_run_imports_no_jit) and the estimator runs on the kernels
    # navd build-kernels compiled ahead of time (numpy where they are not built)
    assert one["MemoryDenyWriteExecute"] == "yes" and "NAVD_NO_NUMBA=1" in s["Environment"]
    assert one["PrivateUsers"] == "yes"


def test_run_imports_no_jit():
    """What ``navd run`` loads before it starts: the whole CLI (every command's parser) and
    the daemon with its estimator, as systemd's MemoryDenyWriteExecute=yes will run it."""
    code = ("import sys; from navd import cli; from navd.app import daemon; cli.build_parser(); "
            "from navd.estimator.backends.select import get_kernels; k = get_kernels(); "
            "print(k.name, sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numba', 'llvmlite', 'scipy', 'matplotlib') or m.startswith('navd.sim')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "NAVD_NO_NUMBA": "1"})
    assert done.returncode == 0, done.stderr
    # the kernels navd build-kernels compiled (conftest builds them): numba's code, no numba
    assert done.stdout.split(" ", 1) == ["aot", "[]\n"], done.stdout


def test_install_renders_exec_channel_and_home_binds(installed):
    root, result = installed
    s = unit_settings((root / "etc/systemd/system/navd.service").read_text())
    exec_start = s["ExecStart"][0].split()
    assert exec_start[:1] == inst.exec_command()[:1]
    assert Path(exec_start[0]).is_absolute() and Path(exec_start[0]).exists()
    assert exec_start[exec_start.index("--channel") + 1] == "vcan0"
    assert s["BindsTo"] == ["sys-subsystem-net-devices-vcan0.device"]
    assert "sys-subsystem-net-devices-vcan0.device" in s["After"][0]
    homes = inst.home_paths()
    if homes:  # this Python lives under /root or /home: only those folders, read-only
        assert s["ProtectHome"] == ["tmpfs"]
        assert s["BindReadOnlyPaths"][0].split() == [str(p) for p in homes]
        assert all(p.exists() for p in homes)
    else:
        assert s["ProtectHome"] == ["yes"] and "BindReadOnlyPaths" not in s
    net = (root / "etc/systemd/network/80-navd-vcan0.network").read_text()
    assert "\nName=vcan0\n" in net and "\nBitRate=250000\n" in net and "\nRestartSec=100ms\n" in net


def test_installed_config_loads_from_its_new_home(installed):
    root, _ = installed
    cfg = load_config(root / "etc/navd/navd.yaml")
    assert cfg.can.channel == "vcan0"
    assert cfg.car.dbc.resolve() == (root / "etc/navd/dbc/reference_car.dbc").resolve()
    # the RAV4 profile moved too and still finds its DBC
    rav4 = (root / "etc/navd/cars/toyota-rav4.yaml").read_text()
    assert "dbc: ../dbc/toyota_nodsu_pt_generated.dbc" in rav4


def test_reinstall_never_overwrites_the_config(installed):
    root, _ = installed
    cfg = root / "etc/navd/navd.yaml"
    edited = cfg.read_text().replace("state_hz: 50.0", "state_hz: 25.0")
    assert edited != cfg.read_text()
    cfg.write_text(edited)
    again = inst.install(root, channel="vcan0")
    assert cfg in again.kept and cfg not in again.written
    assert cfg.read_text() == edited
    assert load_config(cfg).output.state_hz == 25.0
    assert root / "etc/systemd/system/navd.service" in again.written


def test_bad_interface_or_config_is_an_error_naming_it(tmp_path):
    with pytest.raises(inst.NavdError, match="not a valid interface name"):
        inst.install(tmp_path / "r1", channel="can 0")
    bad = tmp_path / "bad.yaml"
    bad.write_text("car: nowhere.yaml\n")
    with pytest.raises(inst.ConfigError, match=r"navd\.yaml"):
        inst.install(tmp_path / "r2", config=bad)


def test_a_folder_the_service_user_cannot_enter_is_named(tmp_path):
    """A checkout in a 0700 folder (``mktemp -d``): under DynamicUser, systemd's exec fails
    with "Permission denied" (seen in UML, status 203/EXEC). install-service refuses it and
    names the folder; above a bind point (the unit's fresh /tmp or home) nothing is checked."""
    top = tmp_path / "fresh-Ab12"
    venv = top / ".venv"
    (venv / "bin").mkdir(parents=True)
    exe = venv / "bin" / "navd"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    top.chmod(0o700)
    # the checkout bound into the private /tmp: its own mode counts, pytest's 0700 above it not
    assert inst.unreachable_dirs([exe], [top]) == [(top, 0o700)]
    top.chmod(0o755)
    assert inst.unreachable_dirs([exe], [top]) == []
    # a venv under /tmp is bound itself (tmp_paths): install-service checks from there down
    venv.chmod(0o700)
    with pytest.raises(inst.NavdError, match=rf"{re.escape(str(venv))} is mode 0700.*o\+x"):
        inst.install(tmp_path / "root", channel="vcan0", python=str(venv / "bin" / "python"))
    venv.chmod(0o755)
    assert inst.install(tmp_path / "root", channel="vcan0", python=str(venv / "bin" / "python")).exec_start


def test_cli_prints_the_systemctl_commands(tmp_path):
    root = tmp_path / "root"
    done = subprocess.run([sys.executable, "-m", "navd", "install-service", "--root", str(root),
                           "--channel", "vcan0", "--no-network"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"wrote {root}/etc/systemd/system/navd.service" in done.stdout
    assert "systemctl enable --now navd.service" in done.stdout
    assert not (root / "etc/systemd/network").exists()
    refused = subprocess.run([sys.executable, "-m", "navd", "install-service", "--root",
                              str(root), "--enable"], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 1 and "error: --enable" in refused.stderr


MDWE_CHILD = r'''
import ctypes, sys
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
    print("no-mdwe", ctypes.get_errno()); sys.exit(0)
from navd import cli
from navd.app import daemon
cli.build_parser()
from navd.estimator.backends.select import get_kernels
print(get_kernels().name)
'''


def test_numba_under_real_mdwe_falls_back_to_numpy():
    """The kernel's own W^X (prctl PR_SET_MDWE, what MemoryDenyWriteExecute=yes sets up, Linux
    >= 6.3) with numba allowed and no kernels built ahead of time (``NAVD_NO_AOT=1``; with them,
    tests/test_kernels_aot.py): ``import numba`` raises PermissionError (not ImportError), and
    navd must carry on with numpy and say so, not crash at start."""
    env = {k: v for k, v in os.environ.items() if k != "NAVD_NO_NUMBA"}
    env["NAVD_NO_AOT"] = "1"
    done = subprocess.run([sys.executable, "-c", MDWE_CHILD], capture_output=True, text=True,
                          timeout=60, env=env)
    assert done.returncode == 0, done.stderr
    if done.stdout.startswith("no-mdwe"):
        pytest.skip(f"this kernel has no PR_SET_MDWE (errno {done.stdout.split()[1]})")
    assert done.stdout.strip() == "numpy"
    assert "numba unusable (PermissionError" in done.stderr
    assert "else on numpy" in done.stderr


def test_checkout_under_tmp_is_bound_into_the_private_tmp(tmp_path, analyze):
    """PrivateTmp=yes gives navd an empty /tmp: a venv or checkout that lives there (a CI clone)
    is bound in read-only, and the private /tmp and the exposure stay as shipped."""
    text = (inst.SYSTEMD_DIR / inst.UNIT_NAME).read_text()
    unit = inst.render_unit(text, exec_argv=["/tmp/ci/.venv/bin/navd"], channel="vcan0",
                            tmp_binds=[Path("/tmp/ci")])
    lines = unit.splitlines()
    i = lines.index("PrivateTmp=yes")
    assert "BindReadOnlyPaths=/tmp/ci" in lines[i + 1:i + 3]
    path = tmp_path / "navd.service"
    path.write_text(unit)
    out = subprocess.run([analyze, "security", "--offline=true", str(path)], capture_output=True, text=True)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out.stdout + out.stderr)
    assert m and float(m.group(1)) <= 1.5, out.stdout[-500:]
