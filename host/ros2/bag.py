"""ROS 2 MCAP bags of a run: the messages of `polo.ros2.convert`, as rosbag2's MCAP storage writes them.

Profile ``ros2``; one schema per type (encoding ``ros2msg``: the concatenated ``.msg`` definitions, so a reader
needs no ROS installation), messages CDR-encoded (the same XCDR1 bytes as on the DDS wire), log and publish time
the message's stamp; each channel carries rosbag2's ``offered_qos_profiles`` (transient local for
``/tf_static``). Written to ``FILE.partial`` and renamed when closed, so a bag is never half written.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from polo import __version__
from polo.errors import PoloError
from polo.ros2.convert import DIAGNOSTICS_TOPIC, TF_STATIC_TOPIC, record_from_string
from polo.ros2.qos import TF_STATIC_QOS, TopicQos


class BagWriter:
    """Messages to a ROS 2 MCAP bag at ``path``; ``qos`` is what the channels say they were offered with."""

    def __init__(self, path: str | os.PathLike[str], qos: TopicQos = TopicQos()) -> None:
        from mcap.well_known import Profile
        from mcap.writer import Writer

        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._qos = qos
        self._file: IO[bytes] | None = open(self._tmp, "wb")  # noqa: SIM115 -- closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile=Profile.ROS2, library=f"polo {__version__}")
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self.count = 0

    def _channel(self, topic: str, cls: type) -> int:
        from mcap.well_known import MessageEncoding, SchemaEncoding

        from polo.ros2.messages import definition, ros_type

        if topic not in self._channels:
            if cls not in self._schemas:
                self._schemas[cls] = self._writer.register_schema(ros_type(cls), SchemaEncoding.ROS2,
                                                                  definition(cls).encode())
            qos = TF_STATIC_QOS if topic == TF_STATIC_TOPIC else self._qos
            self._channels[topic] = self._writer.register_channel(topic, MessageEncoding.CDR, self._schemas[cls],
                                                                  {"offered_qos_profiles": qos.yaml()})
        return self._channels[topic]

    def write(self, topic: str, message: Any, when_ns: int) -> None:
        """One message on ROS topic ``topic`` at ``when_ns`` (ns since the epoch)."""
        channel = self._channel(topic, type(message))
        self._writer.add_message(channel, log_time=when_ns, publish_time=when_ns,
                                 data=message.serialize(use_version_2=False), sequence=self._sequence)
        self._sequence += 1
        self.count += 1

    def close(self) -> None:
        """Finish the file (summary and index) and move it into place."""
        if self._file is None:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()
            self._file = None
        os.replace(self._tmp, self.path)

    def discard(self, keep_partial: bool = False) -> None:
        """Give up an unfinished bag: its ``.partial`` file is deleted, or kept (for ``mcap recover``)."""
        if self._file is not None:
            self._file.close()
            self._file = None
            if not keep_partial:
                self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class BagContents:
    """What a POLO bag holds: the fix records (from ``/NS/fixes``), health lines, the mounting transform and
    the message count of every topic with its ROS 2 type."""

    fixes: list[dict[str, Any]] = field(default_factory=list)
    health: list[str] = field(default_factory=list)
    mount: dict[str, Any] | None = None
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"fixes": self.fixes, "health": self.health, "mount": self.mount, "topics": self.topics}


def read_bag(path: str | os.PathLike[str]) -> BagContents:
    """Read a bag back: messages decoded from the schemas embedded in it (mcap-ros2-support)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = BagContents()
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            # In file order: the order the run wrote its fixes (stamps of a replay may repeat).
            for schema, channel, _, message in reader.iter_decoded_messages(log_time_order=False):
                name = schema.name if schema is not None else "?"
                entry = out.topics.setdefault(channel.topic, {"type": name, "messages": 0})
                entry["messages"] += 1
                if channel.topic.endswith("/fixes") and name == "std_msgs/msg/String":
                    out.fixes.append(record_from_string(message))
                elif channel.topic == DIAGNOSTICS_TOPIC:
                    out.health.extend(s.message for s in message.status)
                elif channel.topic == TF_STATIC_TOPIC and message.transforms:
                    tf = message.transforms[0]
                    out.mount = {"parent": tf.header.frame_id, "child": tf.child_frame_id,
                                 "translation_m": [tf.transform.translation.x, tf.transform.translation.y,
                                                   tf.transform.translation.z],
                                 "rotation_xyzw": [tf.transform.rotation.x, tf.transform.rotation.y,
                                                   tf.transform.rotation.z, tf.transform.rotation.w]}
        except (McapError, ValueError, KeyError, EOFError, struct.error) as exc:
            raise PoloError(f"{path} is not a readable MCAP bag ({exc}); give a bag written by `polo bag` or "
                            "`polo run --bag`") from None
    return out
