"""The messages of some topics of an MCAP file, decoded, in file order, and its metadata
records: what ``read_log`` iterates.

The ``mcap`` library reads the summary, the chunk index and each chunk record; the records
inside a chunk are walked here with ``struct`` (the library builds a Python object per
record: for a 600 s log at 10 Hz, 19,000 messages, that was 0.2 s of its ~0.5 s of reading).
The messages are decoded by the same ``mcap_protobuf`` decoders as the library's
``iter_decoded_messages``. A file without a chunk index (an unfinished recording, a
writer that leaves the summary out) is read by the library's own iteration; so are the
metadata records of a file whose summary does not index them (the library's seeking reader
finds none there).

Errors are the library's (``McapError``), ``ValueError``/``struct.error`` for a damaged
chunk: the caller turns them into one line.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO, Any, Iterator, Sequence

from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.reader import McapReader, NonSeekingReader
from mcap.records import Chunk, Metadata
from mcap_protobuf.decoder import DecoderFactory

__all__ = ["iter_topic_messages", "iter_metadata"]

_OP_MESSAGE = 0x05
#: opcode (1 B) and length (8 B) before every record
_RECORD_HEAD = struct.Struct("<BQ")
#: a message record's fixed fields: channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<HIQQ")


def iter_topic_messages(f: IO[bytes], reader: McapReader, topics: Sequence[str],
                        validate_crcs: bool = True) -> Iterator[tuple[str, Any]]:
    """(topic, decoded message) of the messages on ``topics`` of the open file ``f`` (read by
    ``reader``, made with ``make_reader(f)``), in file order."""
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        for _schema, channel, _msg, decoded in reader.iter_decoded_messages(topics=list(topics), log_time_order=False):
            yield channel.topic, decoded
        return
    wanted = set(topics)
    factory = DecoderFactory()
    decoders: dict[int, tuple[str, Any]] = {}
    for cid, ch in summary.channels.items():
        if ch.topic in wanted:
            schema = summary.schemas.get(ch.schema_id)
            decoder = factory.decoder_for(ch.message_encoding, schema)
            if decoder is None:
                raise ValueError(f"no decoder for message encoding {ch.message_encoding!r} of {ch.topic}")
            decoders[cid] = (ch.topic, decoder)
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if not any(cid in decoders for cid in index.message_index_offsets):
            continue
        f.seek(index.chunk_start_offset + _RECORD_HEAD.size)
        data = _chunk_records(Chunk.read(ReadDataStream(f)), validate_crcs)
        end, off = len(data), 0
        while off < end:
            op, length = _RECORD_HEAD.unpack_from(data, off)
            body = off + _RECORD_HEAD.size
            off = body + length
            if off > end:
                raise ValueError("chunk record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                channel_id = _MESSAGE_HEAD.unpack_from(data, body)[0]
                hit = decoders.get(channel_id)
                if hit is not None:
                    yield hit[0], hit[1](data[body + _MESSAGE_HEAD.size:off])
                elif channel_id not in summary.channels:  # as the library: a damaged or foreign file
                    raise ValueError(f"message on channel {channel_id}, which the file's summary does not list")


def iter_metadata(f: IO[bytes], reader: McapReader) -> Iterator[Metadata]:
    """The metadata records of the open file ``f`` (read by ``reader``): through the summary's
    index where it has one, else by reading the file from its start."""
    summary = reader.get_summary()
    if summary is not None and not summary.metadata_indexes:
        f.seek(0)
        yield from NonSeekingReader(f).iter_metadata()
        return
    yield from reader.iter_metadata()


def _chunk_records(chunk: Chunk, validate_crc: bool) -> bytes:
    """The chunk's records, decompressed (and checked against its CRC, where it has one)."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        raise UnsupportedCompressionError(chunk.compression)
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk decompresses to {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if validate_crc and chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch (damaged file)")
    return data
