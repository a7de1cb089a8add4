"""Repair of a bag: ``timo bag repair``.

For a recording cut short (a killed recorder, a full disk, power loss) and for a damaged file:
the bag is checked as every reader checks it (:mod:`timo_recorder.bag_check`), and each MCAP
file that fails a check is rewritten from what passed: the schemas and channels, the
messages of the chunks whose CRCs and layout are sound (in log-time order), the attachments
and metadata records; with chunk, data-section and summary CRCs, indexes and statistics.
What cannot be trusted is dropped, counted and reported, never rewritten with fresh
checksums: a damaged chunk's messages per topic (from its message index, when that is
readable), the bytes after the point where a cut-short file stops.  ``metadata.yaml`` is
rewritten from the repaired files; its ``custom_data`` keeps the recorder's notes and gets
``timo_recorder.repair`` (JSON: what was dropped, where the file was cut, the backups), which
:mod:`timo_analysis.analysis` reports as incomplete input.

Nothing is lost or overwritten: before anything is written the input is checked (a file
that is not MCAP at all, an empty one, a foreign MCAP are refused and left as they are; a
bag that passes every check is left alone), each replaced file is kept as ``<file>.broken``
(``.broken.1``, ``.broken.2``, ... if that name is taken: a second repair never overwrites
the first one's backup), and a replaced ``metadata.yaml`` likewise.  Only ``--no-backup``
(``keep_backup=False``) replaces files without keeping them.  A repaired file replaces the
original only after it passed the same checks.
"""
from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from timo_recorder.bag_check import FileCheck, check_file
from timo_recorder.bag_reader import Bag, BagError, _metadata_document, bag_files, raw_messages
from timo_recorder.bag_writer import LIBRARY, RESERVE_NAME, ROS_DISTRO, metadata_document

__all__ = ['RepairResult', 'repair']

#: custom_data key of what a repair did (read by timo_analysis.analysis).
REPAIR_KEY = 'timo_recorder.repair'


@dataclass
class RepairResult:
    """What :func:`repair` did."""

    path: Path
    changed: bool = False
    messages: int = 0                                   # messages in the repaired bag
    counts: dict[str, int] = field(default_factory=dict)        # topic → messages kept
    dropped: dict[str, int] = field(default_factory=dict)       # topic → messages dropped
    dropped_unknown_chunks: int = 0     # damaged chunks whose messages could not be counted
    cut_at: dict[str, int] = field(default_factory=dict)        # file → where it stopped
    lost_bytes: int = 0                 # bytes after the cut of cut-short files
    problems: list[str] = field(default_factory=list)   # what the check found
    backups: list[Path] = field(default_factory=list)
    rewritten: list[Path] = field(default_factory=list)
    metadata_written: bool = False

    @property
    def dropped_messages(self) -> int:
        return sum(self.dropped.values())


def _free_backup(path: Path) -> Path:
    """``<path>.broken``, else the first free ``<path>.broken.<k>``."""
    candidate = path.with_name(path.name + '.broken')
    k = 0
    while candidate.exists() or candidate.is_symlink():
        k += 1
        candidate = path.with_name(f'{path.name}.broken.{k}')
    return candidate


def _keep_as_backup(path: Path) -> Path:
    """Keep ``path``'s contents under a fresh backup name, never over an existing file (a
    hard link, so ``path`` can then be replaced atomically; a rename where links fail)."""
    while True:
        backup = _free_backup(path)
        try:
            os.link(path, backup)           # fails if the name was taken meanwhile
        except FileExistsError:
            continue
        except OSError:                     # no hard links here: check, then rename
            if backup.exists():
                continue
            os.rename(path, backup)
        return backup


def _bag_directory(path: Path, files: list[Path]) -> Path | None:
    """The bag directory whose metadata.yaml describes ``files`` (None: a bare file that is
    not part of a bag directory; its folder's metadata.yaml is not ours to write)."""
    if path.is_dir():
        return path
    parent = path.parent
    document, _ = _metadata_document(parent / 'metadata.yaml')
    if document is not None and path.name in (document.get('relative_file_paths') or []):
        return parent
    if re.fullmatch(re.escape(parent.name) + r'_\d+\.mcap', path.name):
        return parent
    return None


def _rewrite(check: FileCheck, result: RepairResult) -> tuple[Path, dict[int, int]]:
    """Write the trusted contents of a checked file to a temporary file beside it; returns
    (temporary path, messages written per new channel id)."""
    directory = check.path.parent
    handle, temp_name = tempfile.mkstemp(prefix=check.path.name + '.', suffix='.repairing',
                                         dir=directory)
    temp = Path(temp_name)
    counts: dict[int, int] = {}
    try:
        with os.fdopen(handle, 'wb') as stream:
            writer = Writer(stream, chunk_size=1 << 20, compression=CompressionType.ZSTD,
                            index_types=IndexType.ALL, use_chunking=True, use_statistics=True,
                            use_summary_offsets=True, enable_crcs=True, enable_data_crcs=True)
            writer.start(profile=check.profile or 'ros2', library=LIBRARY + ' (repaired)')
            schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                          for sid, s in sorted(check.schemas.items())}
            channel_ids = {}
            for cid, c in sorted(check.channels.items()):
                channel_ids[cid] = writer.register_channel(
                    c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                    dict(c.metadata))
                counts[channel_ids[cid]] = 0
            for log_time, cid, sequence, publish_time, data in raw_messages(check):
                new = channel_ids.get(cid)
                if new is None:                  # no channel record: cannot be read
                    name = f'channel {cid} (no channel record)'
                    result.dropped[name] = result.dropped.get(name, 0) + 1
                    continue
                writer.add_message(new, log_time, data, publish_time, sequence)
                counts[new] += 1
            distro = ROS_DISTRO
            for record in check.metadata:
                if record.name == 'rosbag2':
                    distro = record.metadata.get('ROS_DISTRO', distro) or distro
                else:
                    writer.add_metadata(record.name, dict(record.metadata))
            for attachment in _attachments(check):
                writer.add_attachment(attachment.create_time, attachment.log_time,
                                      attachment.name, attachment.media_type, attachment.data)
            writer.add_metadata('rosbag2', {'ROS_DISTRO': distro})
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return temp, counts


def _add_earlier(note: dict, earlier_text: str | None) -> None:
    """A bag repaired before: what that repair dropped stays counted (the totals add up)."""
    try:
        earlier = json.loads(earlier_text) if earlier_text else None
    except ValueError:
        earlier = None
    if not isinstance(earlier, dict):
        return
    for topic, count in (earlier.get('dropped_messages') or {}).items():
        if isinstance(count, int):
            note['dropped_messages'][topic] = note['dropped_messages'].get(topic, 0) + count
    for key in ('dropped_unknown_chunks', 'lost_bytes', 'repairs'):
        if isinstance(earlier.get(key), int):
            note[key] += earlier[key]
    note['cut_at'] = note['cut_at'] or earlier.get('cut_at')
    note['backups'] = list(earlier.get('backups') or []) + note['backups']


def _attachments(check: FileCheck):
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.records import Attachment
    with open(check.path, 'rb') as stream:
        for offset in check.attachments:
            stream.seek(offset + 1)
            length = int.from_bytes(stream.read(8), 'little')
            yield Attachment.read(ReadDataStream(BytesIO(stream.read(length))))


def repair(bag: str | Path, keep_backup: bool = True) -> RepairResult:
    """Repair a bag (see the module docstring).

    :param bag: the bag directory or one of its .mcap files.
    :param keep_backup: keep each replaced file as ``<file>.broken[.<k>]`` (False only on an
        explicit request: ``timo bag repair --no-backup``).
    :raises BagError: nothing to repair from (not MCAP, empty, a foreign MCAP, no bag).
    """
    path = Path(bag)
    files = bag_files(path)
    checked = Bag(path, strict=False)
    result = RepairResult(path, problems=[p.text for p in checked.problems])
    for check in checked.checks:
        if not check.is_mcap:
            raise BagError(f'{check.path}: {check.problems[0].text}; nothing to repair from, '
                           'nothing was changed')
    unrepairable = [p for p in checked.problems if not p.repairable]
    if unrepairable:
        raise BagError(f'{path}: {unrepairable[0].text}: timo bag repair cannot make this a '
                       'ROS 2 bag; nothing was changed')
    directory = _bag_directory(path, files)
    if directory is not None:
        # the disk space a killed recorder held for its summary (never part of the bag)
        (directory / RESERVE_NAME).unlink(missing_ok=True)
    if checked.whole:
        result.messages = checked.message_count
        result.counts = {name: info.count for name, info in checked.topics.items()}
        return result
    replaced: list[tuple[FileCheck, Path]] = []
    per_file_counts: dict[Path, dict[str, int]] = {}
    try:
        for check in checked.checks:
            topics = check.topic_names()
            for damaged in check.damaged:
                if damaged.channel_counts is None:
                    result.dropped_unknown_chunks += 1
                else:
                    for cid, n in damaged.channel_counts.items():
                        name = topics.get(cid, f'channel {cid}')
                        result.dropped[name] = result.dropped.get(name, 0) + n
            if check.readable_to is not None:
                result.cut_at[check.path.name] = check.readable_to
                result.lost_bytes += check.size - check.readable_to
            if not check.problems:
                per_file_counts[check.path] = {
                    topics[cid]: n for cid, n in check.counts.items() if cid in topics}
                continue
            temp, counts = _rewrite(check, result)
            verified = check_file(temp)
            if verified.problems or verified.message_count != sum(counts.values()):
                temp.unlink(missing_ok=True)
                raise BagError(f'{check.path}: the repaired file does not pass its own checks '
                               f'({verified.problems[0].text if verified.problems else "count"}'
                               '); nothing was changed')
            replaced.append((check, temp))
            names = verified.topic_names()
            per_file_counts[check.path] = {names[cid]: n for cid, n in counts.items()}
    except BaseException:
        for _, temp in replaced:
            temp.unlink(missing_ok=True)
        raise
    for check, temp in replaced:
        if keep_backup:
            result.backups.append(_keep_as_backup(check.path))
        os.replace(temp, check.path)
        result.rewritten.append(check.path)
    result.changed = bool(replaced)
    for counts in per_file_counts.values():
        for name, n in counts.items():
            result.counts[name] = result.counts.get(name, 0) + n
    result.messages = sum(result.counts.values())
    if directory is not None:
        _write_metadata(directory, checked, result, keep_backup)
        result.changed = True
    return result


def _write_metadata(directory: Path, checked: Bag, result: RepairResult,
                    keep_backup: bool) -> None:
    """metadata.yaml of the repaired files, keeping the recorder's custom_data."""
    old = checked.custom_data
    after = Bag(directory, strict=False)
    files = after.files
    topics = []
    for name, info in after.topics.items():
        topics.append((name, info.type, info.qos, info.type_hash, info.count))
    custom = dict(old)
    note = {'dropped_messages': dict(result.dropped),
            'dropped_unknown_chunks': result.dropped_unknown_chunks,
            'cut_at': result.cut_at or None, 'lost_bytes': result.lost_bytes,
            'backups': [p.name for p in result.backups], 'problems': result.problems,
            'repairs': 1}
    _add_earlier(note, old.get(REPAIR_KEY))
    custom[REPAIR_KEY] = json.dumps(note, sort_keys=True)
    document = metadata_document(files[0].name, topics, after.start_ns, after.end_ns, custom)
    info = document['rosbag2_bagfile_information']
    info['relative_file_paths'] = [f.name for f in files]
    info['files'] = []
    for check in after.checks:
        info['files'].append({
            'path': check.path.name,
            'starting_time': {'nanoseconds_since_epoch': check.start_ns or 0},
            'duration': {'nanoseconds': (check.end_ns or 0) - (check.start_ns or 0)},
            'message_count': check.message_count})
    target = directory / 'metadata.yaml'
    temp = target.with_name('metadata.yaml.repairing')
    temp.write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=False))
    if (target.exists() or target.is_symlink()) and keep_backup:
        backup = _keep_as_backup(target)
        result.backups.append(backup)
        note['backups'].append(backup.name)
        custom[REPAIR_KEY] = json.dumps(note, sort_keys=True)
        info['custom_data'] = custom
        temp.write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=False))
    os.replace(temp, target)
    result.metadata_written = True
