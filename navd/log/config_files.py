"""A configuration's files as a log's attachments, and the configuration back from them.

The daemon and the replay attach the files a ``Config`` was read from to the MCAP log they
write, named ``<role>/<file name>`` (``log_attachments``; no directory of this machine in a
name), so that ``navd replay LOG`` rebuilds the configuration from the log alone
(``config_from_attachments``), also from a log written otherwise (matched by file name).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import yaml

from navd.config import Config, load_config, parse_yaml
from navd.errors import ConfigError

#: roles of ``Config.sources`` and the attachment directory each is stored under
ROLES = ("config", "car", "car_dbc", "output_dbc")


def log_attachments(config: Config) -> dict[str, bytes]:
    """The files of ``config`` as MCAP attachments: ``{"<role>/<file name>": bytes}``, role one
    of ``ROLES`` (config first, so NavLog takes it as the config). No directory of this machine
    is in a name."""
    names = {"config": config.file.name if config.file is not None else "navd.yaml",
             "car_dbc": config.car.dbc.name, "output_dbc": config.output.dbc_path.name}
    if "car" in config.sources:
        names["car"] = _car_file_name(config)
    out: dict[str, bytes] = {}
    for role in ROLES:
        if role in config.sources:
            out[f"{role}/{names[role]}"] = bytes(config.sources[role])
    return out


def config_attachment_name(atts: Mapping[str, bytes]) -> str | None:
    """The name of the ``config/`` attachment of ``log_attachments``'s kind, or None."""
    return next((n for n in atts if _role_of(n)[0] == "config"), None)


def _car_file_name(config: Config) -> str:
    # bytes the config loader has read already: the same loader, so its bounds hold here too
    raw = parse_yaml(config.sources.get("config", b""), "config") or {}
    car = raw.get("car") if isinstance(raw, dict) else None
    return Path(car).name if isinstance(car, str) else "car.yaml"


def _role_of(name: str) -> tuple[str | None, str]:
    head, _, base = name.rpartition("/")
    return (head if head in ROLES else None), (base or name)


def config_from_attachments(atts: Mapping[str, bytes], workdir: str | os.PathLike,
                            config_name: str | None = None) -> Config:
    """Rebuild the Config a log was written with from its attachments.

    The YAML is rewritten into ``workdir`` with the car profile inline and its DBC paths
    pointing to the attached DBCs written beside it, then loaded with ``load_config`` (so the
    same validation applies). Attachments are matched by role (``<role>/<name>``, as
    ``log_attachments`` writes them) and, for logs written otherwise, by the file names the
    config refers to (``car: FILE``, ``car.dbc``, ``output.dbc``). Raises ConfigError naming
    the attachment that is missing.
    """
    work = Path(workdir)
    by_role: dict[str, tuple[str, bytes]] = {}
    by_base: dict[str, tuple[str, bytes]] = {}
    for name, data in atts.items():
        role, base = _role_of(name)
        if role is not None:
            by_role.setdefault(role, (name, data))
        by_base.setdefault(base, (name, data))
    cname, cdata = _config_file(atts, by_role, config_name)
    raw = _yaml(cdata, cname)
    car = raw.get("car")
    if isinstance(car, str):
        hit = by_role.get("car") or by_base.get(Path(car).name)
        if hit is None:
            raise ConfigError(f"the config names car file {car!r}, which is not attached", key=cname)
        car_raw = _yaml(hit[1], hit[0])
        car = car_raw.get("car")
    if not isinstance(car, dict):
        raise ConfigError("car: must be a mapping or a car file", key=cname)
    car = dict(car)
    dbc_ref = car.get("dbc")
    if not isinstance(dbc_ref, str):
        raise ConfigError("car.dbc: missing", key=cname)
    hit = by_role.get("car_dbc") or by_base.get(Path(dbc_ref).name)
    if hit is None:
        raise ConfigError(f"car.dbc {Path(dbc_ref).name!r} is not attached", key=cname)
    work.mkdir(parents=True, exist_ok=True)
    car_dbc = work / ("car-" + Path(dbc_ref).name)
    car_dbc.write_bytes(hit[1])
    car["dbc"] = str(car_dbc)
    raw["car"] = car
    out = dict(raw.get("output") or {})
    if out.get("dbc"):
        hit = by_role.get("output_dbc") or by_base.get(Path(out["dbc"]).name)
        if hit is None:
            raise ConfigError(f"output.dbc {Path(out['dbc']).name!r} is not attached", key=cname)
        out_dbc = work / ("output-" + Path(out["dbc"]).name)
        out_dbc.write_bytes(hit[1])
        out["dbc"] = str(out_dbc)
        raw["output"] = out
    path = work / "config.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return load_config(path)


def _config_file(atts: Mapping[str, bytes], by_role: Mapping[str, tuple[str, bytes]],
                 config_name: str | None) -> tuple[str, bytes]:
    """The attachment that is the configuration (name, bytes): by role, else by the name the
    log's metadata gives, else the YAML that is not a bare car file."""
    if "config" in by_role:
        return by_role["config"]
    if config_name is not None and config_name in atts:
        return config_name, atts[config_name]
    # the config is the YAML that is not a bare car file (a car file has only ``car:``)
    yamls = [n for n in atts if n.lower().endswith((".yaml", ".yml"))]
    cands = [n for n in yamls if not _is_car_file(atts[n])] or yamls
    if not cands:
        raise ConfigError("the log has no configuration attached (give one with --config)",
                          key="attachments")
    return cands[0], atts[cands[0]]


def _yaml(data: bytes, name: str) -> dict:
    raw = parse_yaml(data, name)  # navd's one YAML loader: size, alias expansion and depth bounded
    if not isinstance(raw, dict):
        raise ConfigError("the top level must be a mapping", key=name)
    return raw


def _is_car_file(data: bytes) -> bool:
    try:
        raw = parse_yaml(data, "")
    except ConfigError:
        return False
    return isinstance(raw, dict) and set(raw) == {"car"} and isinstance(raw["car"], dict)
