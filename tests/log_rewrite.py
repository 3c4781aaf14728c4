"""Copy a ride log record by record with changes: damaged and edited logs for the tests."""

from mcap.reader import make_reader
from mcap.writer import Writer

from replay import format as logformat


def rewrite(source, target, message=lambda topic, seq, data: data, metadata=lambda name, data: data,
            drop_topic=None, expand=None):
    """Copy a ride log record by record, changing messages (None drops one) and metadata.
    ``expand(topic, seq, log_time, data)``, when given, returns the messages written in
    a message's place instead, as (sequence, log time, data) tuples: none, the message
    again (a duplicate), one held back from before (a reorder)."""
    with open(source, "rb") as f, open(target, "wb") as out:
        reader = make_reader(f)
        writer = Writer(out)
        writer.start(profile=logformat.PROFILE, library="test")
        schema_ids, channel_ids = {}, {}
        for schema, channel, msg in reader.iter_messages():
            if channel.topic == drop_topic:
                continue
            if channel.id not in channel_ids:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                channel_ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                                  schema_ids[schema.id])
            if expand is not None:
                for sequence, log_time, data in expand(channel.topic, msg.sequence, msg.log_time, msg.data):
                    writer.add_message(channel_ids[channel.id], log_time, data, log_time, sequence)
                continue
            data = message(channel.topic, msg.sequence, msg.data)
            if data is not None:
                writer.add_message(channel_ids[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, metadata(record.name, dict(record.metadata)))
        writer.finish()
