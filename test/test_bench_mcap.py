"""The rows of `bench mcap` write the same messages, so that their costs compare like for like."""

from mcap.reader import make_reader

from benchmarks.mcap_write import ROWS, _messages


def _read(path):
    with open(path, "rb") as fh:
        return [
            (ch.topic, msg.log_time, msg.publish_time, msg.sequence, msg.data)
            for _s, ch, msg in make_reader(fh).iter_messages()
        ]


def test_every_row_writes_the_same_messages_as_the_mcap_package(tmp_path):
    msgs = _messages(2500)  # more than one batch, a batch cut short at the end
    got = {}
    for name, fn in ROWS.items():
        path = tmp_path / f"{len(got)}.mcap"
        fn(str(path), msgs)
        got[name] = _read(path)
    first = got["mcap.writer.Writer.add_message"]
    assert len(first) == 2500 and [m[4] for m in first] == msgs
    for name, rows in got.items():
        assert rows == first, name
