"""Repair of a bag whose recording was cut short (SIGKILL, power loss): ``timo bag repair``.

:func:`repair` rewrites the bag's MCAP file from its readable records (summary, indexes,
statistics) and rewrites ``metadata.yaml``.
"""
from __future__ import annotations

import os
from pathlib import Path

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from timo_recorder.bag_writer import (
    LIBRARY,
    ROS_DISTRO,
    _Stream,
    _UnbufferedSink,
    write_metadata,
)

__all__ = ['repair']


def _readable_records(path: Path):
    """Schemas, channels and messages of every complete record of a possibly truncated file,
    in file order; stops at the first incomplete or corrupt record."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    error = None
    with open(path, 'rb') as stream:
        try:
            for record in StreamReader(stream, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
        except Exception as exc:  # noqa: BLE001 - truncated or torn: keep what was complete
            error = f'{type(exc).__name__}: {exc}'
    return schemas, channels, messages, error


def repair(bag: str | Path, keep_backup: bool = True) -> dict:
    """Rewrite a bag's MCAP file from its readable chunks (summary, indexes, statistics) and
    rewrite metadata.yaml.  For a recording cut short (SIGKILL, power loss).

    :param bag: the bag directory or its .mcap file.
    :param keep_backup: keep the original as ``<file>.broken`` (else it is replaced).
    :return: {'path', 'messages', 'counts', 'stopped_at' (why reading stopped, or None)}.
    """
    path = Path(bag)
    if path.is_dir():
        candidates = sorted(path.glob('*.mcap'))
        if not candidates:
            raise FileNotFoundError(f'no .mcap file in {path}')
        mcap_path, directory = candidates[0], path
    else:
        mcap_path, directory = path, path.parent
    schemas, channels, messages, error = _readable_records(mcap_path)
    temp = mcap_path.with_name(mcap_path.name + '.repairing')
    sink = _UnbufferedSink(temp)
    writer = Writer(_Stream(sink), chunk_size=1 << 20, compression=CompressionType.ZSTD,
                    index_types=IndexType.ALL)
    writer.start(profile='ros2', library=LIBRARY + ' (repaired)')
    schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                  for sid, s in schemas.items()}
    channel_ids, counts = {}, {}
    for cid, c in channels.items():
        channel_ids[cid] = writer.register_channel(
            c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata))
        counts[cid] = 0
    start = end = None
    written = 0
    for m in messages:
        if m.channel_id not in channel_ids:
            continue
        writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time,
                           m.sequence)
        counts[m.channel_id] += 1
        written += 1
        start = m.log_time if start is None else min(start, m.log_time)
        end = m.log_time if end is None else max(end, m.log_time)
    writer.add_metadata('rosbag2', {'ROS_DISTRO': ROS_DISTRO})
    writer.finish()
    sink.fsync()
    sink.close()
    if keep_backup:
        os.replace(mcap_path, mcap_path.with_name(mcap_path.name + '.broken'))
    os.replace(temp, mcap_path)
    old_custom = {}
    meta_path = directory / 'metadata.yaml'
    if meta_path.exists():
        try:
            old = yaml.safe_load(meta_path.read_text())['rosbag2_bagfile_information']
            old_custom = old.get('custom_data') or {}
        except Exception:  # noqa: BLE001 - a stale or torn metadata.yaml is simply replaced
            old_custom = {}
    custom = dict(old_custom)
    custom['timo_recorder.repaired'] = 'true'
    topics = []
    for cid, c in channels.items():
        qos_text = c.metadata.get('offered_qos_profiles', '')
        topics.append((c.topic, schemas[c.schema_id].name if c.schema_id in schemas else '',
                       yaml.safe_load(qos_text) or [] if qos_text else [],
                       c.metadata.get('topic_type_hash', ''), counts[cid]))
    write_metadata(directory, mcap_path, topics, start, end, custom)
    return {'path': str(mcap_path), 'messages': written,
            'counts': {channels[cid].topic: n for cid, n in counts.items()},
            'stopped_at': error}
