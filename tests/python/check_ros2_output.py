#!/usr/bin/env python3
"""Checks harl's ROS 2 label channel with two public ROS 2 decoders.

    python3 tests/python/check_ros2_output.py PROTOBUF_OUT.mcap CDR_OUT.mcap

Both files are `harl label` outputs of the same input, the first with the label channel
as protobuf, the second with `--label-encoding cdr`. Every `/harl/reward` message of the
second is decoded by mcap-ros2-support (its decoder, from the schema the log embeds) and
by rosbags (its type store, the types registered from that same schema text), and must
equal the protobuf label of the same frame field for field (an absent optional is an
empty float64[<=1] in ROS 2). Exits 1 with the first difference.
"""

import math
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.msg import get_types_from_msg

FIELDS = ["reward", "safety", "efficiency", "smoothness", "unsafe", "risk_probability", "risk_total",
          "risk_pedestrian", "risk_crossing", "risk_history", "speed_mps", "acceleration_mps2", "dt_s"]
OPTIONAL = ["pedestrian_distance_m", "action"]


def protobuf_labels(path):
    out = []
    with open(path, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[ProtobufDecoders()]).iter_decoded_messages(
                topics=["/harl/reward"], log_time_order=False):
            assert channel.message_encoding == "protobuf", channel.message_encoding
            row = {k: getattr(decoded, k) for k in FIELDS}
            for k in OPTIONAL:
                row[k] = getattr(decoded, k) if decoded.HasField(k) else None
            row["stamp"] = (decoded.timestamp.seconds, decoded.timestamp.nanos)
            out.append((message.log_time, row))
    return out


def ros2_rows(msg, get):
    row = {k: get(msg, k) for k in FIELDS}
    for k in OPTIONAL:
        values = list(get(msg, k))
        assert len(values) <= 1, (k, values)
        row[k] = values[0] if values else None
    stamp = get(msg, "timestamp")
    row["stamp"] = (get(stamp, "sec"), get(stamp, "nanosec"))
    return row


def cdr_labels(path):
    """(log_time, row) by mcap-ros2-support and by rosbags, in file order."""
    store = get_typestore(Stores.EMPTY)
    by_mcap, by_rosbags = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2Decoders()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/harl/reward"],
                                                                               log_time_order=False):
            assert channel.message_encoding == "cdr", channel.message_encoding
            assert schema.encoding == "ros2msg" and schema.name == "harl_msgs/msg/RewardLabel", schema
            if schema.name not in store.types:
                store.register(get_types_from_msg(schema.data.decode(), schema.name))
            by_mcap.append((message.log_time, ros2_rows(decoded, getattr)))
            other = store.deserialize_cdr(message.data, schema.name)
            by_rosbags.append((message.log_time, ros2_rows(other, getattr)))
    return by_mcap, by_rosbags


def same(a, b):
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def main():
    proto_path, cdr_path = sys.argv[1], sys.argv[2]
    expected = protobuf_labels(proto_path)
    by_mcap, by_rosbags = cdr_labels(cdr_path)
    if not expected:
        sys.exit(f"{proto_path}: no labels")
    for name, got in (("mcap-ros2-support", by_mcap), ("rosbags", by_rosbags)):
        if len(got) != len(expected):
            sys.exit(f"{cdr_path} ({name}): {len(got)} labels, expected {len(expected)}")
        for (t, want), (u, row) in zip(expected, got):
            if t != u:
                sys.exit(f"{cdr_path} ({name}): label at {u} ns, expected {t} ns")
            for key, value in want.items():
                if not same(value, row[key] if not isinstance(row[key], bool) else row[key]):
                    if not (key == "unsafe" and bool(row[key]) == value):
                        sys.exit(f"{cdr_path} ({name}) at {t} ns: {key} = {row[key]!r}, expected {value!r}")
    print(f"{cdr_path}: {len(expected)} ROS 2 labels decode equal to the protobuf ones (mcap-ros2-support, rosbags)")


if __name__ == "__main__":
    main()
