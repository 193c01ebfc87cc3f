"""Strings that came from outside (a log's metadata, a frame, a file name) made safe to print.

A log or a config can carry any bytes. Printed as they are, an ANSI escape sequence in an MCAP
attachment's name can recolour or rewrite the user's terminal, and a megabyte-long value makes an
error message unreadable. ``printable`` escapes control characters and bounds the length.
"""

from __future__ import annotations

#: characters printed as they are: everything but C0/C1 controls and DEL (tab and newline too
#: are escaped: one value never spans lines of an error message)
_KEEP = frozenset(range(0x20, 0x7F))


def printable(value: object, limit: int = 200) -> str:
    """``value`` as text with control characters escaped (``\\x1b``) and at most ``limit``
    characters, an ellipsis and the full length said when cut."""
    s = value if isinstance(value, str) else repr(value) if not isinstance(value, bytes) else value.decode(
        "utf-8", "backslashreplace")
    n = len(s)
    if n > limit:
        s = s[:limit]
    out = []
    for ch in s:
        o = ord(ch)
        if o in _KEEP or (o > 0x9F and ch.isprintable()):
            out.append(ch)
        elif o <= 0xFF:
            out.append(f"\\x{o:02x}")
        else:
            out.append(f"\\u{o:04x}")
    text = "".join(out)
    return f"{text}... ({n} characters)" if n > limit else text
