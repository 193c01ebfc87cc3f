"""How a value from a file is shown in a config error: bounded, escaped, named by its YAML type,
and an unknown name with the closest known one."""

from __future__ import annotations

import difflib
import reprlib
from typing import Any, Iterable

from navd.textsafe import printable

#: a value from a file, shown in a message: a few items and characters of it, never the whole
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 4, 4, 4, 60, 60


def show(v: Any) -> str:
    """``repr(v)`` bounded (reprlib stops at a few items, so a huge value costs nothing) and with
    control characters escaped."""
    return printable(_REPR.repr(v))


def yaml_name(v: Any) -> str:
    """The YAML name of ``v``'s type: null, boolean, integer, number, string, list, mapping."""
    return {type(None): "null", bool: "boolean", int: "integer", float: "number", str: "string",
            list: "list", dict: "mapping"}.get(type(v), type(v).__name__)


def unknown(what: str, name: Any, known: Iterable[str]) -> str:
    """``unknown WHAT 'name'`` with the closest known name, or a dozen of the known ones."""
    known = list(known)
    close = difflib.get_close_matches(str(name), known, n=1, cutoff=0.6)
    if close:
        hint = f"; did you mean {close[0]!r}?"
    else:  # a DBC may have hundreds of messages: a dozen, and how many there are
        shown = ", ".join(printable(str(k), 60) for k in known[:12])
        hint = f"; known: {shown}" + (f", ... ({len(known)} in all)" if len(known) > 12 else "")
    return f"unknown {what} {show(name)}{hint}"
