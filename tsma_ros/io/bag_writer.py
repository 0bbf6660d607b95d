"""rosbag2 bag folders (metadata.yaml + one MCAP file, ros2 profile, cdr) written without rclpy.

The mcap writer does not add ``offered_qos_profiles`` to channel metadata; rosbag2 needs it to
replay with the recorded QoS, so every channel gets it here, and metadata.yaml repeats it.
"""

from __future__ import annotations

import os
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from .msgdefs import MSGDEFS

_INFINITE = {"sec": 9223372036, "nsec": 854775807}


@dataclass(frozen=True)
class Qos:
    """The rmw QoS of a recorded publisher (rmw enum values)."""

    reliable: bool = True
    transient_local: bool = False
    depth: int = 10

    def to_yaml(self) -> str:
        profile = {
            "history": 1,  # keep last
            "depth": self.depth,
            "reliability": 1 if self.reliable else 2,
            "durability": 1 if self.transient_local else 2,
            "deadline": dict(_INFINITE),
            "lifespan": dict(_INFINITE),
            "liveliness": 1,
            "liveliness_lease_duration": dict(_INFINITE),
            "avoid_ros_namespace_conventions": False,
        }
        return yaml.safe_dump([profile], sort_keys=False)


SENSOR_QOS = Qos(reliable=False, depth=5)
RELIABLE_QOS = Qos(reliable=True, depth=100)
LATCHED_QOS = Qos(reliable=True, transient_local=True, depth=1)


FLOAT64_MULTIARRAY = "std_msgs/msg/Float64MultiArray"


def _float64_multiarray(encoder):
    """A Float64MultiArray encoder whose data go as one block: the layout by the general encoder
    (with no data), then the sequence's length, CDR's alignment to 8 (counted from after the
    4-byte encapsulation header) and the doubles. mcap_ros2's encoder packs them one by one in
    Python: for the node's 2 km /tsma/geometry window, 24,000 of them, 15 ms of every phase."""

    def encode(message: dict) -> bytes:
        data = np.ascontiguousarray(message["data"], dtype="<f8").ravel()
        head = encoder({**message, "data": []})
        if data.size == 0:
            return head
        body = bytearray(head[:-4])  # the empty sequence's length is the last 4 bytes
        body += struct.pack("<I", data.size)
        body += b"\0" * ((-(len(body) - 4)) % 8)
        body += data.tobytes()
        return bytes(body)

    return encode


class BagWriter:
    """Write a rosbag2 bag folder. The folder appears under its name only when closed cleanly.

    While writing, everything goes to ``<folder>.partial``; ``close()`` writes metadata.yaml and
    renames it. A run that fails leaves no folder that looks like a complete bag.
    """

    def __init__(self, folder: str | Path, *, atomic: bool = True, chunk_size: int = 256 * 1024,
                 file_name: str | None = None) -> None:
        self.folder = Path(folder)
        self._atomic = atomic
        self._work = self.folder.with_name(self.folder.name + ".partial") if atomic else self.folder
        if self._work.exists() and atomic:
            shutil.rmtree(self._work)
        self._work.mkdir(parents=True, exist_ok=True)
        self.file_name = file_name or f"{self.folder.name}_0.mcap"
        self._stream = open(self._work / self.file_name, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=Profile.ROS2, library="tsma_ros")
        self._schemas: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._channels: dict[str, tuple[int, str, Qos]] = {}
        self._counts: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._t_min: int | None = None
        self._t_max: int | None = None
        self._closed = False
        self._custom: dict[str, str] = {}

    def set_custom_data(self, values: dict[str, str]) -> None:
        """Key-value strings about the recording (``vehicle_id``): in metadata.yaml's ``custom_data``,
        as rosbag2 keeps them, and in an MCAP metadata record ``tsma``, so a lone .mcap has them too."""
        self._custom.update({str(k): str(v) for k, v in values.items()})
        self._writer.add_metadata("tsma", dict(self._custom))

    def add_topic(self, topic: str, msgtype: str, qos: Qos) -> None:
        if msgtype not in self._schemas:
            text = MSGDEFS[msgtype]
            self._schemas[msgtype] = self._writer.register_schema(
                name=msgtype, encoding=SchemaEncoding.ROS2, data=text.encode()
            )
            enc = serialize_dynamic(msgtype, text)[msgtype]
            self._encoders[msgtype] = _float64_multiarray(enc) if msgtype == FLOAT64_MULTIARRAY else enc
        cid = self._writer.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.CDR,
            schema_id=self._schemas[msgtype],
            metadata={"offered_qos_profiles": qos.to_yaml()},
        )
        self._channels[topic] = (cid, msgtype, qos)
        self._counts[topic] = 0
        self._seq[topic] = 0

    def write(self, topic: str, message: dict, time_ns: int) -> None:
        """Write a message given as a nested dict of its fields; log time = time_ns."""
        _, msgtype, _ = self._channels[topic]
        self.write_raw(topic, self._encoders[msgtype](message), time_ns)

    def write_raw(self, topic: str, data: bytes, time_ns: int) -> None:
        """Write a message already serialised as CDR (e.g. copied from another bag)."""
        cid, _, _ = self._channels[topic]
        self._writer.add_message(channel_id=cid, log_time=time_ns, publish_time=time_ns, data=data,
                                 sequence=self._seq[topic])
        self._seq[topic] += 1
        self._counts[topic] += 1
        self._t_min = time_ns if self._t_min is None else min(self._t_min, time_ns)
        self._t_max = time_ns if self._t_max is None else max(self._t_max, time_ns)

    def flush(self) -> None:
        """Finish the chunk in progress and push it to disk: a power cut keeps what is written."""
        self._writer.flush()
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def metadata(self) -> dict:
        start = self._t_min or 0
        duration = (self._t_max or 0) - start
        total = sum(self._counts.values())
        topics = [
            {
                "topic_metadata": {
                    "name": topic,
                    "type": msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": qos.to_yaml(),
                    "type_description_hash": "",
                },
                "message_count": self._counts[topic],
            }
            for topic, (_, msgtype, qos) in self._channels.items()
        ]
        return {
            "rosbag2_bagfile_information": {
                "version": 8,
                "storage_identifier": "mcap",
                "duration": {"nanoseconds": duration},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": total,
                "topics_with_message_count": topics,
                "compression_format": "",
                "compression_mode": "",
                "relative_file_paths": [self.file_name],
                "files": [
                    {
                        "path": self.file_name,
                        "starting_time": {"nanoseconds_since_epoch": start},
                        "duration": {"nanoseconds": duration},
                        "message_count": total,
                    }
                ],
                "custom_data": dict(self._custom),
                "ros_distro": "jazzy",
            }
        }

    def close(self) -> None:
        if self._closed:
            return
        self._writer.finish()
        self._stream.close()
        (self._work / "metadata.yaml").write_text(yaml.safe_dump(self.metadata(), sort_keys=False))
        if self._atomic:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            os.replace(self._work, self.folder)
        self._closed = True

    def abort(self) -> None:
        """Drop a failed bag: nothing is left under the bag's name."""
        if self._closed:
            return
        try:
            self._stream.close()
        finally:
            if self._atomic:
                shutil.rmtree(self._work, ignore_errors=True)
            self._closed = True

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}
