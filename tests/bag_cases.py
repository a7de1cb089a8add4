"""Bags for the bad-input tests: a small twin bag of several chunks, and the ways a bag goes
wrong (cut short, bit-flipped, foreign, empty, random, a missing or wrong metadata.yaml).

The records of a file are walked here with a few lines of independent code (opcode, length:
the MCAP framing) so that the tests know where each record is without asking the reader under
test; the messages a file still holds are counted with the ``mcap`` package's own
StreamReader (with CRC validation), not with ours.
"""
from __future__ import annotations

import os
import shutil
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

MAGIC = b'\x89MCAP0\r\n'
OPCODES = {1: 'header', 2: 'footer', 3: 'schema', 4: 'channel', 5: 'message', 6: 'chunk',
           7: 'message_index', 8: 'chunk_index', 9: 'attachment', 10: 'attachment_index',
           11: 'statistics', 12: 'metadata', 13: 'metadata_index', 14: 'summary_offset',
           15: 'data_end'}
PERIOD_NS = 500_000
TOPICS = ('/boundary_state', '/command')


@dataclass(frozen=True)
class Record:
    offset: int
    opcode: int
    length: int                     # of the body

    @property
    def name(self) -> str:
        return OPCODES.get(self.opcode, hex(self.opcode))

    @property
    def end(self) -> int:
        return self.offset + 9 + self.length


def records(data: bytes) -> list[Record]:
    """The top-level records of a whole MCAP file, in order."""
    out, pos = [], 8
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from('<BQ', data, pos)
        out.append(Record(pos, opcode, length))
        pos += 9 + length
    return out


def count_messages(path: Path) -> int:
    """Messages the mcap package's StreamReader reads (CRCs validated) before it stops."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    count = 0
    with open(path, 'rb') as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                count += isinstance(record, Message)
        except Exception:  # noqa: BLE001 - the torn or damaged place ends the count
            pass
    return count


def chunk_message_count(path: Path, chunk: Record) -> int:
    """Messages inside one (sound) chunk, decoded by the mcap package."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    data = path.read_bytes()[chunk.offset + 9:chunk.end]
    parsed = Chunk.read(ReadDataStream(BytesIO(data)))
    return sum(isinstance(r, Message) for r in breakup_chunk(parsed, validate_crc=True))


def write_twin_bag(directory: Path, periods: int = 400, chunk_size: int = 8192) -> Path:
    """A bag directory as the recorder writes it: boundary_state and command every period
    (JointState, stamps k Tc), small chunks (several of them), metadata.yaml with the
    recorder's custom_data."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from timo_msgs_py import convert, topics
    from timo_recorder.bag_writer import BagWriter
    with BagWriter(directory, chunk_size=chunk_size, custom_data={
            'timo_recorder.stamp_gaps': '{"boundary_state": 0, "clock": 0, "command": 0}'}) \
            as bag:
        state = bag.add_topic(TOPICS[0], 'sensor_msgs/msg/JointState', topics.CONTROL_QOS)
        command = bag.add_topic(TOPICS[1], 'sensor_msgs/msg/JointState', topics.CONTROL_QOS)
        for k in range(periods):
            stamp = k * PERIOD_NS
            values = [0.001 * k + i for i in range(10)]
            bag.write(state, serialize_message(convert.measurement_to_msg(values, stamp)),
                      log_time=stamp)
            bag.write(command, serialize_message(convert.command_to_msg(
                [0.5, -0.25, 0.125], stamp, JointState())), log_time=stamp)
    return directory


def mcap_of(bag: Path) -> Path:
    return bag / f'{bag.name}_0.mcap'


def copy_bag(source: Path, target: Path) -> Path:
    """A copy of a bag directory under a new name (its file renamed to match)."""
    shutil.copytree(source, target)
    old = target / f'{source.name}_0.mcap'
    new = mcap_of(target)
    old.rename(new)
    metadata = target / 'metadata.yaml'
    if metadata.exists():
        metadata.write_text(metadata.read_text().replace(old.name, new.name))
    return target


def flip(path: Path, offset: int, count: int = 64) -> None:
    """Flip every bit of ``count`` bytes from ``offset``."""
    data = bytearray(path.read_bytes())
    for i in range(offset, offset + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def write_foreign_mcap(path: Path) -> Path:
    """A valid MCAP file that is no ROS 2 bag: JSON messages with a jsonschema schema."""
    from mcap.writer import Writer
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='', library='a foreign writer')
        schema = writer.register_schema('Point', 'jsonschema', b'{"type": "object"}')
        channel = writer.register_channel('/points', 'json', schema)
        for k in range(20):
            writer.add_message(channel, k * 1000, b'{"x": %d}' % k, k * 1000)
        writer.finish()
    return path
