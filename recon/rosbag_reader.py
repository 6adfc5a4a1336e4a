"""Reading ROS bags through `rosbags` (pure Python, no ROS install): rosbag2 directories (metadata.yaml with
.db3 or .mcap storage) and ROS 1 .bag files, giving the same index and the same normalised records as
`recon.mcap_reader`, so the rest of recon reads a bag exactly as it reads an MCAP log.

- `is_bag(path)`: a directory (rosbag2), a `.bag` file (ROS 1) or a lone `.db3` file.
- `read_index(path) -> mcap_reader.LogIndex`: topics with their message type (`sensor_msgs/msg/Image`, ...),
  counts and time ranges (one pass over the message stamps), the bag's time span and a fingerprint
  (SHA-256 of metadata.yaml and the storage files, or of the .bag file).
- `BagLog(path).messages(topics)`: each message deserialised by rosbags (the bag's own message definitions,
  else the ROS 2 Humble / ROS 1 Noetic type store) and normalised by mcap_reader's normaliser; a message
  that does not deserialise is a `BadMsg`.

Salvage: a ROS 1 bag whose index is missing or unreadable (a recorder killed before it wrote the index at
the end) is read record by record with rosbags' own record reader (`Header.read`), chunk after chunk, up to
the first unreadable record; the report then says how many messages were read. A rosbag2 storage file that
fails part-way stops the reading there, and the report says so. Bags carry no MCAP metadata or attachments:
no site record, no structure model, no ground truth.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable, Iterable, Iterator
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1.reader import Header, ReaderError, RecordType, decompressors, read_uint32
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

from aerial_common.errors import InputFileError
from recon import mcap_reader as mr

BAG_SUFFIXES = (".bag", ".db3")


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (with or without its metadata.yaml: a missing one is reported on reading), a ROS 1
    .bag file, or a lone rosbag2 .db3 file."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file() or any(
            p.suffix in (".db3", ".mcap") for p in path.iterdir()
        )
    return path.suffix in BAG_SUFFIXES


def _check_bag(path: Path) -> None:
    """The clear one-line errors for a bag that cannot be opened at all."""
    if not path.exists():
        raise InputFileError(f"{path}: no such file or directory")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            raise InputFileError(
                f"{path}: no metadata.yaml (a rosbag2 directory needs it; `ros2 bag reindex` rebuilds it)"
            )
        try:
            info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
            files = [path / p for p in info["relative_file_paths"]]
        except Exception as exc:  # malformed YAML, or not rosbag2's layout
            raise InputFileError(f"{meta}: unreadable ({type(exc).__name__}: {exc})") from None
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise InputFileError(f"{path}: storage file {missing[0]} named by metadata.yaml is missing")
    elif path.suffix == ".db3":
        raise InputFileError(f"{path}: a rosbag2 storage file; give its directory (with metadata.yaml)")


def _typestore_for(path: Path) -> Any:
    return get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)


def _plain(obj: Any) -> Any:
    """A rosbags message as plain Python: dataclasses -> dicts, uint8 arrays -> bytes, other arrays -> lists
    (mcap_reader's normaliser reads dicts, as it does Foxglove JSON)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = [f.name for f in dataclasses.fields(obj) if not f.name.startswith("__")]
        return {n: _plain(getattr(obj, n)) for n in names}
    if isinstance(obj, np.ndarray):
        return obj.tobytes() if obj.dtype == np.uint8 else obj.tolist()
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def _fingerprint(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(p.name.encode())
        with open(p, "rb") as f:
            for block in iter(lambda f=f: f.read(1 << 20), b""):
                h.update(block)
    return "bag-sha256:" + h.hexdigest()


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    return path.stat().st_size


# --- ROS 1 salvage: the records one after another --------------------------------------------------------
@dataclasses.dataclass
class _Ros1Salvage:
    """What a record-by-record pass over a damaged ROS 1 bag found."""

    connections: dict[int, tuple[str, str, str]]  # conn id -> (topic, msgtype, message definition)
    messages: list[tuple[int, int, bytes]]  # (conn id, time ns, raw data)
    error: str
    bytes_read: int


def _ros1_records(src: BinaryIO) -> Iterator[tuple[Header, bytes, bool]]:
    """(header, data, whole) of each record from the current position to the end; the last one may be cut
    short (`whole` False). Raises at a record whose header is unreadable."""
    while True:
        head = src.read(4)
        if not head:
            return
        src.seek(-len(head), os.SEEK_CUR)
        header = Header.read(src)
        size = read_uint32(src)
        data = src.read(size)
        yield header, data, len(data) == size
        if len(data) < size:
            return


def _salvage_ros1(path: Path) -> _Ros1Salvage:
    conns: dict[int, tuple[str, str, str]] = {}
    msgs: list[tuple[int, int, bytes]] = []
    error = ""
    pos = 0

    def take(header: Header, data: bytes) -> None:
        op = header.get_uint8("op")
        if op == RecordType.CONNECTION:
            # A connection record's data is itself a header: Header.read wants its length in front.
            ch = Header.read(BytesIO(len(data).to_bytes(4, "little") + data))
            typ = ch.get_string("type")
            conns[header.get_uint32("conn")] = (
                header.get_string("topic"),
                f"{typ.split('/')[0]}/msg/{typ.split('/')[-1]}",
                ch.get_string("message_definition"),
            )
        elif op == RecordType.MSGDATA:
            msgs.append((header.get_uint32("conn"), header.get_time("time"), data))

    def inner(raw: bytes) -> None:
        for h, d, whole in _ros1_records(BytesIO(raw)):
            if whole:
                take(h, d)

    with open(path, "rb") as f:
        try:
            f.readline()  # the "#ROSBAG V2.0" line
            Header.read(f, RecordType.BAGHEADER)
            f.seek(read_uint32(f), os.SEEK_CUR)  # the bag header's padding
            pos = f.tell()
            for header, data, whole in _ros1_records(f):
                is_chunk = header.get_uint8("op") == RecordType.CHUNK
                compression = header.get_string("compression") if is_chunk else None
                if compression is not None and (whole or compression == "none"):
                    # A chunk cut short still holds whole records when it is uncompressed.
                    try:
                        inner(decompressors[compression](data) if whole else data)
                    except (ReaderError, KeyError, ValueError, OSError, EOFError):
                        if whole:
                            raise
                elif whole:
                    take(header, data)
                if not whole:
                    error = f"the file ends in the middle of a record at byte {pos}"
                    break
                pos = f.tell()
        except (ReaderError, KeyError, ValueError, OSError, EOFError) as exc:
            error = f"reading stopped at byte {pos} ({exc})"
    return _Ros1Salvage(conns, msgs, error, pos)


def _salvage_types(salvage: _Ros1Salvage) -> Any:
    store = get_typestore(Stores.EMPTY)
    types: dict[str, Any] = {}
    for _, msgtype, msgdef in salvage.connections.values():
        try:
            types.update(get_types_from_msg(msgdef, msgtype))
        except Exception:  # a definition rosbags cannot parse: its messages stay undecodable
            continue
    store.register(types)
    return store


# --- the index ---------------------------------------------------------------------------------------------
_INDEX_CACHE: dict[tuple[str, int, int], mr.LogIndex] = {}


def read_index(path: str | Path) -> mr.LogIndex:
    """The bag's index (one pass over the message stamps); cached per process by path, size and mtime."""
    path = Path(path)
    _check_bag(path)
    st = path.stat()
    key = (str(path.resolve()), _size(path), st.st_mtime_ns)
    if key not in _INDEX_CACHE:
        if len(_INDEX_CACHE) > 64:
            _INDEX_CACHE.clear()
        _INDEX_CACHE[key] = _read_index(path)
    return _INDEX_CACHE[key]


def _channel(topic: str, msgtype: str, times: list[int], encoding: str) -> mr.ChannelInfo:
    return mr.ChannelInfo(
        topic=topic,
        schema_name=msgtype,
        schema_encoding="ros1msg" if encoding == "ros1" else "ros2msg",
        message_encoding=encoding,
        count=len(times),
        start_ns=min(times) if times else 0,
        end_ns=max(times) if times else 0,
    )


def _read_index(path: Path) -> mr.LogIndex:
    times: dict[str, list[int]] = {}
    types: dict[str, str] = {}
    problem, truncated, indexed = "", False, True
    encoding = "ros1" if path.suffix == ".bag" else "cdr"
    try:
        with AnyReader([path], default_typestore=_typestore_for(path)) as reader:
            for c in reader.connections:
                types.setdefault(c.topic, c.msgtype)
                times.setdefault(c.topic, [])
            try:
                for c, t, _ in reader.messages():
                    times[c.topic].append(int(t))
            except Exception as exc:  # a storage file damaged part-way: what was read counts
                problem, truncated = f"reading stopped ({type(exc).__name__}: {exc})", True
    except (AnyReaderError, ReaderError, OSError) as exc:
        if path.suffix != ".bag":
            raise InputFileError(f"{path}: not a readable rosbag2 bag ({exc})") from None
        salvage = _salvage_ros1(path)
        if not salvage.connections:
            raise InputFileError(f"{path}: not a readable ROS 1 bag ({exc})") from None
        indexed, truncated = False, True
        problem = f"no usable index ({exc}); read record by record"
        for topic, msgtype, _ in salvage.connections.values():
            types.setdefault(topic, msgtype)
            times.setdefault(topic, [])
        for cid, t, _ in salvage.messages:
            times[salvage.connections[cid][0]].append(t)
        if salvage.error:
            problem += f"; {salvage.error}"
    channels = {t: _channel(t, types[t], times[t], encoding) for t in sorted(types)}
    every = [t for ts in times.values() for t in ts]
    return mr.LogIndex(
        path=path,
        size_bytes=_size(path),
        library="rosbags",
        profile="ros1" if encoding == "ros1" else "ros2",
        channels=channels,
        metadata={},
        attachments=[],
        message_count=len(every),
        start_ns=min(every) if every else 0,
        end_ns=max(every) if every else 0,
        indexed=indexed,
        truncated=truncated,
        fingerprint=_fingerprint(path),
        estimated_total=None,
        problem=problem,
    )


# --- messages ----------------------------------------------------------------------------------------------
class BagLog:
    """An open bag with McapLog's interface: `index`, `messages(topics)`, `read_report`, `attachment()`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.index = read_index(self.path)
        self.read_report = mr.ReadReport()

    def close(self) -> None:
        pass

    def __enter__(self) -> BagLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def attachment(self, name: str) -> bytes | None:
        return None  # bags have no attachments

    def messages(self, topics: Iterable[str]) -> Iterator[mr.LogMessage]:
        """Normalised messages of `topics` in time order (ROS 1 salvage: file order)."""
        wanted = set(topics)
        report = mr.ReadReport(expected=sum(c.count for t, c in self.index.channels.items() if t in wanted))
        self.read_report = report
        if not self.index.indexed:
            yield from self._salvaged(wanted, report)
            return
        try:
            with AnyReader([self.path], default_typestore=_typestore_for(self.path)) as reader:
                conns = [c for c in reader.connections if c.topic in wanted]
                if not conns:
                    return
                gen = reader.messages(connections=conns)
                while True:
                    try:
                        c, t, raw = next(gen)
                    except StopIteration:
                        return
                    except Exception as exc:  # storage damaged part-way: keep what was read
                        report.error = f"reading stopped ({type(exc).__name__}: {exc})"
                        return
                    report.read += 1
                    yield from _decoded(c.topic, c.msgtype, int(t), raw, reader.deserialize)
        except (AnyReaderError, ReaderError, OSError) as exc:
            report.error = report.error or f"{type(exc).__name__}: {exc}"

    def _salvaged(self, wanted: set[str], report: mr.ReadReport) -> Iterator[mr.LogMessage]:
        salvage = _salvage_ros1(self.path)
        store = _salvage_types(salvage)
        report.error = salvage.error or "the bag has no usable index"
        for cid, t, raw in salvage.messages:
            topic, msgtype, _ = salvage.connections[cid]
            if topic in wanted:
                report.read += 1
                yield from _decoded(topic, msgtype, t, raw, store.deserialize_ros1)


def _decoded(
    topic: str, msgtype: str, t_ns: int, raw: bytes, deserialize: Callable[[bytes, str], Any]
) -> list[mr.LogMessage]:
    name = mr.normalise_schema_name(msgtype)
    try:
        return mr._normalise(topic, name, t_ns, _plain(deserialize(raw, msgtype)))
    except Exception as exc:  # one message that does not decode is one bad message
        return [mr.BadMsg(topic, t_ns, mr.schema_kind(name), f"{type(exc).__name__}: {exc}")]
