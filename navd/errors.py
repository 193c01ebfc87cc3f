"""The one exception tree of navd.

    NavdError                      every error navd raises on purpose
     +-- ConfigError               bad configuration: names the file, the key and the reason
     +-- DbcError                  a DBC file that cannot be loaded or lacks a message/signal
     +-- InputError                a malformed input (CAN frame, NMEA sentence, gpsd report)
     |    +-- ChecksumError        checksum or CRC mismatch
     +-- BusError                  the CAN interface failed (down, gone, bus-off)
     +-- GnssSourceError           a GNSS source failed (gpsd gone, serial device gone)
     +-- LogError                  an MCAP log cannot be written or read
     +-- EstimatorError            the filter was used wrongly (shapes, order, unknown kind)
     +-- InstanceError             another navd holds the state or log directory (exit 75)
     +-- UsageError                a command line that asks for harm (an output over an input; exit 64)

The CLI turns any NavdError into ``error: <message>`` and an exit status (``exit_code``);
the traceback is printed only with ``--debug``.
"""

from __future__ import annotations

import os


class NavdError(Exception):
    """Base class of every error navd raises on purpose."""

    #: process exit status the CLI uses for this error (sysexits.h)
    exit_code: int = 1


class ConfigError(NavdError):
    """Invalid configuration. Message format: ``FILE: KEY: reason``."""

    exit_code = getattr(os, "EX_CONFIG", 78)

    def __init__(self, reason: str, *, file: str | None = None, key: str | None = None):
        self.file = file
        self.key = key
        self.reason = reason
        parts = [p for p in (file, key) if p]
        super().__init__(": ".join(parts + [reason]))


class DbcError(NavdError):
    exit_code = getattr(os, "EX_DATAERR", 65)


class InputError(NavdError):
    exit_code = getattr(os, "EX_DATAERR", 65)


class ChecksumError(InputError):
    pass


class BusError(NavdError):
    exit_code = getattr(os, "EX_UNAVAILABLE", 69)


class GnssSourceError(NavdError):
    exit_code = getattr(os, "EX_UNAVAILABLE", 69)


class LogError(NavdError):
    exit_code = getattr(os, "EX_IOERR", 74)


class EstimatorError(NavdError):
    exit_code = getattr(os, "EX_SOFTWARE", 70)


class InstanceError(NavdError):
    """Another navd process holds a directory this one needs (``navd.lock``): try later."""

    exit_code = getattr(os, "EX_TEMPFAIL", 75)


class UsageError(NavdError):
    """A command line navd refuses to carry out as given (an output path that is one of its
    inputs): nothing was read or written."""

    exit_code = getattr(os, "EX_USAGE", 64)
