"""Tolerant reading of rosbag2 MCAP bags (a bag folder or a lone .mcap file).

Recordings on a train get cut off by power loss, so the reader walks the records itself instead of
trusting the summary section: every complete message is returned, including those at the start
of a partly written chunk (as far as its compression can be decoded: zstd in blocks of up to
128 KiB, lz4 in frame blocks, uncompressed chunks message by message); a chunk whose CRC does not
match is skipped with a warning. Schemas and channels are taken from the summary section when the
file has one, so a skipped chunk loses only its own messages.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema
from mcap.stream_reader import ReadDataStream

MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """The bag cannot be read at all (missing, not MCAP, no usable data).

    Its message often quotes the bag's own bytes (topic names, types, compression); a damaged
    bag can put a newline or a control byte there, and the user's error must stay one line.
    """

    def __init__(self, message: str) -> None:
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message)))


@dataclass
class TopicData:
    msgtype: str
    schema_text: str
    log_times: list[int] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)


@dataclass
class BagData:
    path: Path
    topics: dict[str, TopicData]
    warnings: list[str]
    truncated: bool = False
    skipped_chunks: int = 0


def find_mcap(path: str | Path) -> Path:
    """The MCAP file of a bag folder (from metadata.yaml if there is one) or the file itself."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise BagError(f"bag not found: {p}")
    meta = p / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = [p / f for f in info.get("relative_file_paths", [])]
            files = [f for f in files if f.is_file()]
            if files:
                return files[0]
        except (yaml.YAMLError, KeyError, TypeError):
            pass
    found = sorted(p.glob("*.mcap"))
    if not found:
        raise BagError(f"no .mcap file in bag folder {p}")
    return found[0]


def read_metadata(path: str | Path) -> dict[str, str]:
    """The recording's key-value data (``vehicle_id``...): metadata.yaml's ``custom_data`` for a bag
    folder, else the MCAP metadata record ``tsma``; {} when it has none."""
    p = Path(path)
    meta = p / "metadata.yaml"
    if p.is_dir() and meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            custom = info.get("custom_data") or {}
            if isinstance(custom, dict) and custom:
                return {str(k): str(v) for k, v in custom.items()}
        except (yaml.YAMLError, KeyError, TypeError):
            pass
    from mcap.reader import make_reader

    try:
        with open(find_mcap(p), "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == "tsma":
                    return dict(m.metadata)
    except BagError:
        raise
    except Exception:  # a damaged or summary-less file: no metadata, the messages may still be read
        return {}
    return {}


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode("utf-8"), pos + 4 + n


def _decompress_partial(compression: str, data: bytes) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    raise BagError(f"unsupported chunk compression '{compression}'")


class _Walker:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, tuple[str, str]] = {}
        self.channels: dict[int, tuple[str, int]] = {}
        self.topics: dict[str, TopicData] = {}
        self.warnings: list[str] = []
        self.truncated = False
        self.skipped = 0

    def records(self, buf: bytes, start: int, inner: bool) -> None:
        """Walk records from start; stops quietly at an incomplete one (inner) or flags truncation."""
        pos = start
        n = len(buf)
        while pos < n:
            if pos + 9 > n:
                self._incomplete(inner, pos, n)
                return
            opcode = buf[pos]
            (length,) = struct.unpack_from("<Q", buf, pos + 1)
            body = pos + 9
            end = body + length
            if opcode == Opcode.FOOTER and not inner:
                return
            if end > n:
                if opcode == Opcode.CHUNK and not inner:
                    self.chunk(buf[body:n], complete=False)
                self._incomplete(inner, pos, n)
                return
            content = buf[body:end]
            if opcode == Opcode.SCHEMA:
                s = Schema.read(ReadDataStream(io.BytesIO(content)))
                self.schemas[s.id] = (s.name, s.data.decode("utf-8", "replace"))
            elif opcode == Opcode.CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(content)))
                self.channels[c.id] = (c.topic, c.schema_id)
            elif opcode == Opcode.MESSAGE:
                self.message(content)
            elif opcode == Opcode.CHUNK and not inner:
                self.chunk(content, complete=True)
            elif opcode == Opcode.DATA_END and not inner:
                return
            pos = end

    def _incomplete(self, inner: bool, pos: int, n: int) -> None:
        if not inner:
            self.truncated = True

    def message(self, content: bytes) -> None:
        if len(content) < 22:
            return
        channel_id, _seq, log_time, _pub = struct.unpack_from("<HIQQ", content, 0)
        ch = self.channels.get(channel_id)
        if ch is None:
            return
        topic, schema_id = ch
        td = self.topics.get(topic)
        if td is None:
            name, text = self.schemas.get(schema_id, ("", ""))
            td = self.topics[topic] = TopicData(name, text)
        td.log_times.append(log_time)
        td.payloads.append(content[22:])

    def chunk(self, content: bytes, complete: bool) -> None:
        try:
            _t0, _t1, usize, crc = struct.unpack_from("<QQQI", content, 0)
            compression, pos = _string(content, 28)
            (dlen,) = struct.unpack_from("<Q", content, pos)
        except (struct.error, UnicodeDecodeError):
            return  # the chunk header itself was cut off: nothing of it can be recovered
        data = content[pos + 8 : pos + 8 + dlen]
        try:
            raw = _decompress_partial(compression, data)
        except BagError:
            raise
        except Exception as exc:  # corrupt compressed stream
            self.skipped += 1
            self.warnings.append(f"chunk at byte {pos}: cannot decompress ({exc.__class__.__name__}), skipped")
            return
        if complete and len(data) == dlen:
            if len(raw) != usize or (crc != 0 and zlib.crc32(raw) != crc):
                self.skipped += 1
                self.warnings.append("a chunk failed its CRC check and was skipped")
                return
        self.records(raw, 0, inner=True)


def read_bag(path: str | Path) -> BagData:
    """Every complete message of the bag, by topic, in file order."""
    mcap = find_mcap(path)
    try:
        buf = mcap.read_bytes()
    except OSError as exc:
        raise BagError(f"cannot read {mcap}: {exc.strerror}") from None
    if not buf.startswith(MAGIC):
        raise BagError(f"{mcap} is not an MCAP file")
    w = _Walker(mcap)
    _summary_channels(mcap, w)
    try:
        w.records(buf, len(MAGIC), inner=False)
    except (struct.error, UnicodeDecodeError, ValueError, McapError) as exc:
        # (McapError: mcap's own record parsers, e.g. EndOfFile in a schema or channel record whose
        # length field was damaged)
        w.truncated = True
        w.warnings.append(f"corrupt record ({exc.__class__.__name__}); reading stopped there")
    if w.truncated:
        w.warnings.insert(0, f"{mcap.name} is truncated (no summary/footer): read every complete message")
    return BagData(mcap, w.topics, w.warnings, w.truncated, w.skipped)


def _summary_channels(mcap: Path, w: _Walker) -> None:
    from mcap.reader import make_reader

    try:
        with open(mcap, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no or broken summary: channels come from the records themselves
        return
    if summary is None:
        return
    for sid, sc in summary.schemas.items():
        w.schemas[sid] = (sc.name, sc.data.decode("utf-8", "replace"))
    for cid, ch in summary.channels.items():
        w.channels[cid] = (ch.topic, ch.schema_id)


def decoder(td: TopicData):
    """A function from CDR bytes to a message object for this topic's schema."""
    from mcap_ros2._dynamic import generate_dynamic

    try:
        return generate_dynamic(td.msgtype, td.schema_text)[td.msgtype]
    except Exception as exc:  # a damaged schema record: the parser raises NameError, KeyError, ...
        raise BagError(f"the schema of {td.msgtype} in the bag cannot be parsed ({exc.__class__.__name__}: "
                       f"{exc})") from None
