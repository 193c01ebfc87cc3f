"""navd's MCAP log: the writer (``NavLog``; ``LogProcess`` runs one in a process of its own),
the crash repair (``recover``) and the reader.

    from navd.log import NavLog, read_log, repair, find_unfinished

Topics, schemas and the on-disk conventions are described in ``navd.log.writer``.
"""

from __future__ import annotations

from navd.log.process import LogProcess
from navd.log.reader import LogSummary, attachments, iter_can_frames, metadata, read_log, summarize
from navd.log.recover import RepairReport, find_unfinished, is_finalised, repair
from navd.log.writer import TOPICS, NavLog, load_schema

__all__ = [
    "NavLog",
    "LogProcess",
    "TOPICS",
    "load_schema",
    "read_log",
    "iter_can_frames",
    "attachments",
    "metadata",
    "summarize",
    "LogSummary",
    "repair",
    "find_unfinished",
    "is_finalised",
    "RepairReport",
]
