"""navd's one YAML reader, for config files and for the config a log carries: bounded in bytes,
in nesting and in what aliases expand to, refusing duplicate keys, and reading nothing but a
regular file."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml

from navd.config.reasons import show, yaml_name
from navd.errors import ConfigError
from navd.textsafe import printable

#: bytes: the largest config or car file navd reads (config/navd.yaml is 9 KB, a car profile 2 KB)
MAX_YAML_BYTES = 256 * 1024
#: the most a YAML document may expand to, counting one per node plus the characters of each
#: scalar, an alias at every place it is used. YAML's aliases share one node, but navd's hash,
#: its error messages and the replay's rewrite of a log's config expand them: a 1.2 KB "billion
#: laughs" file reached 3.4 GB. A document without aliases stays below 2 x its size, so
#: aliases keep working as a shorthand (``period: &p 0.01`` ... ``*p``) and only a blow-up is
#: refused.
MAX_YAML_EXPANDED = 2 * MAX_YAML_BYTES
#: nesting levels: PyYAML composes recursively, "[" x 100000 would end in a RecursionError
MAX_YAML_DEPTH = 64


class _SafeLoader(yaml.SafeLoader):
    """SafeLoader that rejects a key given twice in one mapping (PyYAML keeps the last), limits
    the nesting depth and the expanded size (see MAX_YAML_EXPANDED), and refuses an alias to a
    collection that contains it (a cycle, which nothing could expand)."""

    def __init__(self, stream: Any):
        super().__init__(stream)
        self._depth = 0
        self._expanded = 0
        self._open: set[str] = set()  # anchors of the collections being composed
        self._size: dict[int, int] = {}  # id(node) -> its expanded size

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            if event.anchor in self._open:
                raise yaml.composer.ComposerError(None, None, f"alias *{printable(event.anchor, 40)} refers to a "
                                                  "collection that contains it", event.start_mark)
            node = super().compose_node(parent, index)
            self._grow(self._size.get(id(node), 1), event)
            return node
        if self._depth >= MAX_YAML_DEPTH:
            raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                                              event.start_mark)
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            self._open.add(anchor)
        self._depth += 1
        before = self._expanded
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
            self._open.discard(anchor)
        own = 1 + (len(node.value) if isinstance(node, yaml.ScalarNode) else 0)
        self._grow(own, event)
        self._size[id(node)] = self._expanded - before
        return node

    def _grow(self, n: int, event: Any) -> None:
        self._expanded += n
        if self._expanded > MAX_YAML_EXPANDED:
            raise yaml.composer.ComposerError(
                None, None, f"expands to more than {MAX_YAML_EXPANDED} nodes and characters "
                "(aliases counted at each use)", event.start_mark)


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    seen = set()
    for knode, _ in node.value:
        if knode.tag == "tag:yaml.org,2002:merge":  # ``<<: *base``: its keys may be overridden
            continue
        k = loader.construct_object(knode)
        try:
            hash(k)
        except TypeError:  # ``? [a, b]``: a list or a mapping as a key
            raise yaml.constructor.ConstructorError(
                None, None, f"a key must be a plain value, not {yaml_name(k)}", knode.start_mark) from None
        if k in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {show(k)}", knode.start_mark
            )
        seen.add(k)
    return loader.construct_mapping(node)


_SafeLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_limited(path: Path, limit: int) -> bytes:
    """The bytes of ``path``, which must be a regular file (a symlink to one is fine) of at most
    ``limit`` bytes. Opened without blocking, so a FIFO or a device is refused, not waited on
    or read forever; OSError (with ``strerror`` saying why) otherwise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "a socket"
                    if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise OSError(0, f"{kind}, not a regular file")
        if st.st_size > limit:
            raise OSError(0, f"{st.st_size} bytes, more than the {limit} a config file may have")
        chunks, n = [], 0
        while n <= limit:  # at most limit + 1 bytes, whatever st_size said
            b = os.read(fd, limit + 1 - n)
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > limit:
            raise OSError(0, f"more than the {limit} bytes a config file may have")
        return b"".join(chunks)
    finally:
        os.close(fd)


def parse_yaml(data: bytes, source: str) -> Any:
    """The YAML document in ``data``, read with navd's limits (MAX_YAML_BYTES, MAX_YAML_EXPANDED,
    MAX_YAML_DEPTH, no duplicate keys). ``source`` names it in the ConfigError: a config file or
    a log's attachment, which are read by this one function."""
    src = printable(source)
    if len(data) > MAX_YAML_BYTES:
        raise ConfigError(f"{len(data)} bytes, more than the {MAX_YAML_BYTES} a config file may have", file=src)
    loader = None
    try:
        loader = _SafeLoader(data)  # decodes the stream: non-UTF-8 bytes or a NUL raise here
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise ConfigError(f"invalid YAML: {printable(str(exc).replace(chr(10), chr(32)), 400)}", file=src) from None
    finally:
        if loader is not None:
            loader.dispose()
