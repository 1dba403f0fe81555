"""The byte layout of the MCAP records that this package packs and parses itself (the MCAP
specification, "Records"): the writer's messages and chunks, the readers' checks of chunks, footer
and data section."""

import struct

MAGIC = b"\x89MCAP0\r\n"  # the first (and last) 8 bytes of every MCAP file

# A Message record's fixed part: opcode 0x05, record length, channel id, sequence, log time,
# publish time (the MCAP specification, "Message"); the data follows.
MESSAGE = struct.Struct("<BQHIQQ")
MESSAGE_FIXED = MESSAGE.size - 9  # the record's content before the data: 22 bytes
CHUNK = struct.Struct("<BQQQQI")  # opcode 0x06, length, start, end, uncompressed size, crc
RECORD = struct.Struct("<BQ")  # a record's opcode and content length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # a Message's channel id, sequence, log and publish time
FOOTER = struct.Struct("<BQQQI")  # opcode 0x02, length 20, summary start, offsets start, crc
DATA_END = struct.Struct("<BQI")  # opcode 0x0F, length 4, data section crc
