"""navd's MCAP log: what is logged (``records``: the record kinds, their messages, the
``LogSink`` protocol), the files (``writer.NavLog``; ``process.LogProcess`` runs one in a
process of its own), the crash repair (``recover``) and the reader.

    from navd.log import NavLog, read_log, repair, find_unfinished
"""

from __future__ import annotations

from navd.log.process import LogProcess
from navd.log.reader import LogSummary, attachments, iter_can_frames, metadata, read_log, summarize
from navd.log.recover import RepairReport, find_unfinished, is_finalised, repair
from navd.log.records import TOPICS, LogSink, load_schema
from navd.log.writer import NavLog

__all__ = [
    "NavLog",
    "LogProcess",
    "LogSink",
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
