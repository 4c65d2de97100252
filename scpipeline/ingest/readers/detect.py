"""The kind of a path, from its content (magic bytes, XML root, CSV header), not its suffix."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

__all__ = ["KINDS", "MCAP_MAGIC", "ROS1_MAGIC", "SQLITE_MAGIC", "detect", "storage_files"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"

#: Every kind :func:`detect` can return.
KINDS = ("mcap", "ros1", "ros2-dir", "db3", "commonroad-xml", "csv", "empty", "unknown")

#: Bytes read from the start of a file to recognise it.
_HEAD_BYTES = 8192
#: A CSV header: two or more plausible column names split by one of these separators.
_CSV_SEPARATORS = (",", ";", "\t")
_CSV_NAME = re.compile(r"^[\w .()\[\]/%°#:+\-'\"]{1,100}$")


def detect(path: Path) -> str:
    """The kind of ``path``, from its content: one of :data:`KINDS`."""
    path = Path(path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or storage_files(path):
            return "ros2-dir"
        return "unknown"
    try:
        size = path.stat().st_size
        if size == 0:
            return "empty"
        with path.open("rb") as f:
            head = f.read(_HEAD_BYTES)
    except OSError:
        return "unknown"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"<"):
        return "commonroad-xml" if _xml_root(path) == "commonRoad" else "unknown"
    if _looks_like_csv(head):
        return "csv"
    return "unknown"


def _xml_root(path: Path) -> str | None:
    """Local name of the root element, parsing only up to it; None if not XML."""
    try:
        for _event, elem in ET.iterparse(path, events=("start",)):
            return elem.tag.rsplit("}", 1)[-1]
    except (ET.ParseError, OSError, UnicodeDecodeError):
        return None
    return None


def _looks_like_csv(head: bytes) -> bool:
    if b"\x00" in head:
        return False
    try:
        text = head.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = head.decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes everything
            return False
    lines = text.splitlines()
    if not lines:
        return False
    first = lines[0].strip()
    for sep in _CSV_SEPARATORS:
        names = [n.strip() for n in first.split(sep)]
        if len(names) >= 2 and all(_CSV_NAME.match(n) for n in names if n) and any(names):
            return True
    return False


def storage_files(directory: Path) -> list[Path]:
    """The rosbag2 storage files (``.mcap``, ``.db3``) directly in ``directory``, sorted."""
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix in (".mcap", ".db3"))
