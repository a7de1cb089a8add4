"""Finishing a cut-short MCAP file in place (timo_recorder.finish), what the recorder does when
the disk fills.  The oracle is the whole file read by mcap's own reader: a file cut at any
byte and finished holds exactly the first messages of the whole one, in order, and passes
every check of every reader (timo_recorder.bag_check, mcap's summary-based reader)."""
from __future__ import annotations

from pathlib import Path

import pytest
from bag_cases import mcap_of, records, write_twin_bag
from mcap.reader import make_reader

from timo_recorder.bag_check import check_file
from timo_recorder.finish import FinishError, finish_in_place


@pytest.fixture(scope='module')
def whole(tmp_path_factory) -> tuple[bytes, list[tuple[str, int, bytes]]]:
    bag = write_twin_bag(tmp_path_factory.mktemp('finish') / 'run', periods=300,
                         chunk_size=4096)
    data = mcap_of(bag).read_bytes()
    return data, _messages(mcap_of(bag))


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None
        return [(channel.topic, message.log_time, message.data)
                for _, channel, message in reader.iter_messages(log_time_order=False)]


def _cuts(data: bytes) -> list[int]:
    """Every record boundary and the bytes either side of it, and every 97th byte."""
    cuts = set(range(9, len(data), 97))
    for record in records(data):
        for offset in (record.offset, record.offset + 1, record.end - 1, record.end):
            if 8 < offset < len(data):
                cuts.add(offset)
    return sorted(cuts)


def test_a_file_cut_anywhere_is_finished_with_the_messages_before_the_cut(whole, tmp_path):
    data, messages = whole
    cuts = _cuts(data)
    assert len(cuts) > 300
    path = tmp_path / 'cut.mcap'
    finished_counts = []
    for cut in cuts:
        path.write_bytes(data[:cut])
        try:
            check = finish_in_place(path)
        except FinishError as error:
            # a file cut inside its header holds nothing to finish
            header = records(data)[0]
            assert header.opcode == 1 and cut < header.end, (cut, error)
            assert 'inside its header record' in str(error)
            assert path.read_bytes() == data[:cut]             # left as it was
            continue
        assert not check.problems and check.summary, (cut, check.problems)
        got = _messages(path)
        assert got == messages[:len(got)], cut
        assert check.message_count == len(got)
        finished_counts.append(len(got))
    assert finished_counts == sorted(finished_counts)      # a later cut keeps no fewer
    assert finished_counts[0] == 0 and finished_counts[-1] == len(messages)


def test_a_damaged_file_is_left_for_repair(whole, tmp_path):
    """A chunk whose bytes changed is not finished (repair drops it and counts it)."""
    data, _ = whole
    chunk = next(r for r in records(data) if r.opcode == 6)
    damaged = bytearray(data[:len(data) // 2])
    damaged[chunk.offset + 60] ^= 0xFF
    path = tmp_path / 'damaged.mcap'
    path.write_bytes(bytes(damaged))
    with pytest.raises(FinishError, match='not a sound MCAP file'):
        finish_in_place(path)
    assert path.read_bytes() == bytes(damaged)
    assert check_file(path).damaged
