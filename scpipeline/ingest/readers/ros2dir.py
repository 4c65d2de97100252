"""ROS 2 bag folders: a rosbag2 directory (``metadata.yaml`` + storage files), or a folder of
bare storage files, read through the MCAP and rosbags readers with a fallback.

MCAP-only bags are read file by file with :class:`McapLogReader`; sqlite3 or compressed bags
through rosbags' directory reader (:data:`rosbags.ROS2_DIRECTORY`). When that reader cannot
open the directory, or yields no message although ``metadata.yaml`` counts some (a QoS or
type mismatch between the metadata and the storage), the storage files are read bare and
merged in log-time order.
"""

from __future__ import annotations

import heapq
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from scpipeline.ingest.readers import base, rosbags
from scpipeline.ingest.readers.base import Message, Problem, TopicInfo
from scpipeline.ingest.readers.detect import detect, storage_files
from scpipeline.ingest.readers.mcap import McapLogReader
from scpipeline.ingest.readers.rosbags import RosbagsReader

__all__ = ["Ros2DirReader"]

#: A storage file of a bag folder, read bare.
_Storage = McapLogReader | RosbagsReader


def _load_metadata(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The ``rosbag2_bagfile_information`` mapping, or (None, reason)."""
    yaml_path = path / "metadata.yaml"
    if not yaml_path.is_file():
        return None, None
    try:
        from ruamel.yaml import YAML

        doc = YAML(typ="safe").load(yaml_path.read_text())
        info = doc["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("rosbag2_bagfile_information is not a mapping")
        return info, None
    except Exception as exc:
        return None, f"metadata.yaml unreadable: {base.one_line(exc)}"


class Ros2DirReader(base.BaseReader):
    """A rosbag2 directory (metadata.yaml + storage files), or a folder of storage files.

    MCAP storage files are read with :class:`McapLogReader` (mcap_ros2 decoder), sqlite3
    storage through rosbags' directory reader, falling back to the bare ``.db3`` files when
    the directory cannot be opened or yields no messages although metadata.yaml counts some
    (QoS mismatch). Split bags are merged in log-time order.
    """

    format = "ros2-dir"

    def __init__(self, path: Path, problems: list[Problem] | None = None) -> None:
        super().__init__(path, problems)
        meta, why = _load_metadata(self._path)
        if why:
            self._problem(f"{self.name}/metadata.yaml", why)
        self._meta = meta
        files: list[Path] = []
        if meta is not None:
            for rel in meta.get("relative_file_paths", []) or []:
                p = self._path / Path(str(rel)).name
                if p.is_file():
                    files.append(p)
                else:
                    self._problem(f"{self.name}/{Path(str(rel)).name}", "storage file missing")
        if not files:
            files = storage_files(self._path)
        self._files = files
        self._distro: str | None = meta.get("ros_distro") if meta else None
        self._meta_counts: dict[str, int] = {}
        self._meta_types: dict[str, tuple[str, str]] = {}
        if meta is not None:
            for t in meta.get("topics_with_message_count", []) or []:
                try:
                    tm = t["topic_metadata"]
                    self._meta_counts[tm["name"]] = int(t.get("message_count", 0))
                    self._meta_types[tm["name"]] = (tm["type"], tm["serialization_format"])
                except (KeyError, TypeError, ValueError):
                    continue
        compression = str(meta.get("compression_mode", "") or "").lower() if meta else ""
        self._compressed = compression not in ("", "none")
        self._children: list[_Storage] | None = None
        self._dir_reader: RosbagsReader | None = None
        self._dir_failed = False

    @property
    def bytes_read(self) -> int:
        n = self._bytes_read
        if self._dir_reader is not None:
            n += self._dir_reader.bytes_read
        for c in self._children or []:
            n += c.bytes_read
        return n

    def _bare(self) -> list[_Storage]:
        if self._children is None:
            children: list[_Storage] = []
            for f in self._files:
                kind = detect(f)
                try:
                    if kind == "mcap":
                        children.append(McapLogReader(f, self._problems))
                    elif kind == "db3":
                        children.append(
                            RosbagsReader(f, rosbags.DB3_STORAGE, self._problems, self._distro)
                        )
                    else:
                        self._problem(f"{self.name}/{f.name}", f"storage file is {kind}")
                except Exception as exc:
                    self._problem(f"{self.name}/{f.name}", f"cannot open: {base.one_line(exc)}")
            self._children = children
        return self._children

    def _use_rosbags_dir(self) -> bool:
        if self._meta is None or self._dir_failed:
            return False
        mcap_only = bool(self._files) and all(detect(f) == "mcap" for f in self._files)
        return self._compressed or not mcap_only

    def _rosbags_dir(self) -> RosbagsReader | None:
        if self._dir_reader is None and not self._dir_failed:
            try:
                self._dir_reader = RosbagsReader(
                    self._path, rosbags.ROS2_DIRECTORY, self._problems, self._distro
                )
            except Exception as exc:
                self._dir_failed = True
                self._problem(
                    f"{self.name}/metadata.yaml",
                    f"rosbags cannot open the bag directory ({base.one_line(exc)}); "
                    "reading the storage files bare",
                )
        return self._dir_reader

    def topics(self) -> dict[str, TopicInfo]:
        infos: list[dict[str, TopicInfo]] = []
        if self._use_rosbags_dir() and (d := self._rosbags_dir()) is not None:
            infos.append(d.topics())
        else:
            infos.extend(c.topics() for c in self._bare())
        out: dict[str, TopicInfo] = {}
        for info in infos:
            for name, ti in info.items():
                prev = out.get(name)
                if prev is None:
                    out[name] = ti
                else:
                    n = (
                        None
                        if prev.message_count is None or ti.message_count is None
                        else prev.message_count + ti.message_count
                    )
                    out[name] = TopicInfo(prev.type_name, prev.message_encoding, n)
        for name, ti in list(out.items()):
            if ti.message_count is None and name in self._meta_counts:
                out[name] = TopicInfo(ti.type_name, ti.message_encoding, self._meta_counts[name])
        for name, (typ, enc) in self._meta_types.items():
            if name not in out:
                out[name] = TopicInfo(typ, enc, self._meta_counts.get(name))
        return out

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Message]:
        return self._track(self._messages(topics))

    def _merged_bare(self, topics: Collection[str] | None) -> Iterator[Message]:
        children = self._bare()
        its = [c.messages(topics) for c in children]
        if len(its) == 1:
            yield from its[0]
        else:
            yield from heapq.merge(*its, key=lambda m: m.log_time_ns)

    def _messages(self, topics: Collection[str] | None) -> Iterator[Message]:
        if self._use_rosbags_dir() and (d := self._rosbags_dir()) is not None:
            n = 0
            for msg in d.messages(topics):
                n += 1
                yield msg
            expected = sum(c for t, c in self._meta_counts.items() if topics is None or t in topics)
            if n > 0 or expected == 0:
                return
            self._problem(
                f"{self.name}/metadata.yaml",
                f"0 of {expected} messages matched through the directory (QoS or types in "
                "metadata.yaml differ from the storage); reading the storage files bare",
            )
        yield from self._merged_bare(topics)

    def close(self) -> None:
        super().close()
        if self._dir_reader is not None:
            self._dir_reader.close()
        for c in self._children or []:
            c.close()
