"""Reads a recording's run.mcap with the MCAP project's own Python reader (independent of the Rust writer) and
prints one JSON summary: per topic its schema, encodings and message count; whether log times never go back;
the events in order; the first image's format and leading bytes; the joint states' and goals' field names."""
import base64
import json
import sys

from mcap.reader import make_reader

path = sys.argv[1]
topics = {}
last = -1
in_order = True
events = []
first_image = None
state_keys = None
goal_keys = None
detections = []
with open(path, "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        t = topics.setdefault(channel.topic, {
            "schema": schema.name, "schema_encoding": schema.encoding,
            "message_encoding": channel.message_encoding, "count": 0,
        })
        t["count"] += 1
        if message.log_time < last:
            in_order = False
        last = message.log_time
        body = json.loads(message.data)
        if channel.topic == "/events":
            events.append(body["event"])
        elif channel.topic == "/camera/image" and first_image is None:
            data = base64.b64decode(body["data"])
            first_image = {"format": body["format"], "head": data[:3].hex(), "bytes": len(data),
                           "frame_id": body["frame_id"], "stamp": [body["timestamp"]["sec"], body["timestamp"]["nsec"]]}
        elif channel.topic == "/arm/joint_states" and state_keys is None:
            state_keys = sorted(body.keys())
        elif channel.topic == "/arm/joint_goals" and goal_keys is None:
            goal_keys = sorted(body.keys())
        elif channel.topic == "/detections":
            detections.append({"file": body["file"], "detections": body["detections"]})
print(json.dumps({
    "topics": topics, "in_order": in_order, "events": events, "first_image": first_image,
    "state_keys": state_keys, "goal_keys": goal_keys, "detections": detections,
    "statistics_messages": summary.statistics.message_count if summary and summary.statistics else None,
}))
