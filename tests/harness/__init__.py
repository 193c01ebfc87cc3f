"""Test harness for navd's real parts: SocketCAN and systemd inside User-Mode Linux, gpsd fed
by gpsfake.

    HarnessError                 the harness itself could not do its job
     +-- UmlBootError            UML did not boot or the init script never wrote a status
     +-- UmlTimeout              the UML run outlived its timeout (the console tail is in the text)
     +-- GpsFakeError            gpsfake/gpsd did not start or did not listen

Modules:

- :mod:`harness.uml`: ``run_in_uml(script, outdir=...)`` boots ``linux.uml`` on the host's root
  (read-only), loads the CAN modules, makes ``vcan0``, runs a shell script, returns its status.
- :mod:`harness.umlfetch`: ``./dev setup``'s check that the UML kernel boots on this host, and
  the newer kernel it fetches into ``.venv/uml`` where Debian 12's cannot (AVX-512/AMX CPUs).
- :mod:`harness.systemd_uml`: ``run_systemd_uml(units, enable, test_script, outdir)`` boots a
  real systemd as PID 1 on a copy-on-write root inside UML.
- :mod:`harness.gpsd`: ``GpsFake`` (a private gpsd fed by gpsfake on a free loopback port) and
  ``gpsfake_shell()`` (the same, as shell lines for a script run inside UML).
- :mod:`harness.mcapjs`: ``node_read(path)``, an MCAP file read back by ``@mcap/core`` under
  Node (a reader that is not navd's writer).
"""

from __future__ import annotations


class HarnessError(RuntimeError):
    """The harness could not do its job (not a failure of the code under test)."""


class UmlBootError(HarnessError):
    pass


class UmlTimeout(HarnessError):
    pass


class GpsFakeError(HarnessError):
    pass


__all__ = ["HarnessError", "UmlBootError", "UmlTimeout", "GpsFakeError"]
