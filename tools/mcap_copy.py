"""Copies an MCAP log message by message with the public `mcap` writer, optionally
changing some messages on the way: the one copy loop of the tools and checks that
write variants of a log (tools/flag_sensitivity.py, tests/python/check_verbatim.py,
fixtures/ros2/make_ros2.py).
"""

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def copy(src, dst, edit=None, *, compression=CompressionType.ZSTD, chunk_size=1024 * 1024,
         chunking=True, library=None, finish=None):
    """Writes every message of the log SRC to DST in the order stored, with SRC's
    profile, schemas, channels, times and sequence numbers, and SRC's library name
    unless `library` is given.

    edit(schema, channel, message): the bytes to write for a message, or None to keep
    its own. finish(writer): called before the summary is written (attachments,
    metadata). The writer's chunking and compression are the keyword arguments'."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, chunk_size=chunk_size, compression=compression, use_chunking=chunking)
        header = reader.get_header()
        w.start(profile=header.profile, library=header.library if library is None else library)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                sid = 0
                if schema is not None:
                    if schema.id not in schemas:
                        schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schemas[schema.id]
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                          channel.metadata)
            data = edit(schema, channel, message) if edit is not None else None
            w.add_message(channels[channel.id], message.log_time, message.data if data is None else data,
                          message.publish_time, message.sequence)
        if finish is not None:
            finish(w)
        w.finish()
