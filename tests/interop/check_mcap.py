"""Independent check of a Teleop recording with the Python `mcap` reader.

Reads every message, validates it against the JSON schema its channel declares, and checks that
the docs/CONTRACT.md §9 channels and the `teleop` metadata are present. Prints a JSON summary; exits
non-zero on any failure.

A cleanly closed recording is read with the seeking reader, through its summary and footer; a
file without them is an error unless --truncated-ok is given. With --truncated-ok (a recorder
that was killed), a file whose tail is missing is read front to back with the non-seeking
`StreamReader` (chunk CRCs checked) up to the last complete chunk; the torn tail is reported in
`tail_error`, not as a failure.

usage: check_mcap.py FILE.mcap [--truncated-ok] [--require TOPIC,TOPIC,...]

The summary has: reader ("seeking" or "stream"), complete (footer read), counts per topic,
first/last log_time_ns overall and last_log_time_ns per topic, joint_state_seq_gaps (cycles
missing between consecutive /site/joint_states messages), metadata, errors.
"""
import argparse
import json
import sys

import jsonschema
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

REQUIRED = ["/site/target", "/site/commanded", "/site/measured", "/site/joint_command",
            "/site/joint_states", "/site/wrench", "/site/status", "/operator/cmd"]
MAGIC = b"\x89MCAP0\r\n"


class Check:
    """Accumulates counts, times and schema errors over the messages of one file."""

    def __init__(self):
        self.counts, self.errors, self.schemas = {}, [], {}
        self.first_ns, self.last_ns, self.last_by_topic = None, None, {}
        self.last_js_seq, self.seq_gaps = None, 0

    def message(self, schema, channel, message):
        topic = channel.topic
        self.counts[topic] = self.counts.get(topic, 0) + 1
        t = message.log_time
        self.first_ns = t if self.first_ns is None else min(self.first_ns, t)
        self.last_ns = t if self.last_ns is None else max(self.last_ns, t)
        self.last_by_topic[topic] = max(self.last_by_topic.get(topic, t), t)
        if channel.message_encoding != "json":
            self.errors.append(f"{topic}: message encoding {channel.message_encoding}")
            return
        if schema is None or schema.encoding != "jsonschema":
            self.errors.append(f"{topic}: no jsonschema schema")
            return
        if schema.id not in self.schemas:
            # One validator per schema: jsonschema.validate() would re-check the schema for
            # every message, which dominates the run time on long recordings.
            definition = json.loads(schema.data)
            cls = jsonschema.validators.validator_for(definition)
            cls.check_schema(definition)
            self.schemas[schema.id] = cls(definition)
        try:
            msg = json.loads(message.data)
        except ValueError as e:
            self.errors.append(f"{topic}#{message.sequence}: not JSON: {e}")
            return
        error = next(iter(self.schemas[schema.id].iter_errors(msg)), None)
        if error is not None and len(self.errors) < 20:
            self.errors.append(f"{topic}#{message.sequence}: {error.message}")
        if topic == "/site/joint_states" and isinstance(msg.get("seq"), int):
            if self.last_js_seq is not None and msg["seq"] > self.last_js_seq + 1:
                self.seq_gaps += msg["seq"] - self.last_js_seq - 1
            self.last_js_seq = msg["seq"]


def has_footer(path):
    """Whether the file ends with the MCAP magic and the seeking reader finds its summary."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), 2)
        if f.read() != MAGIC:
            return False
        f.seek(0)
        try:
            return make_reader(f).get_summary() is not None
        except (McapError, ValueError, EOFError):
            return False


def read_seeking(path, check):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            check.message(schema, channel, message)
    return meta


def read_stream(path, check):
    """Front to back; stops at the first record that cannot be read (the torn tail)."""
    meta, schemas, channels = {}, {}, {}
    complete, tail_error = False, None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    meta[record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        check.errors.append(f"message on unknown channel {record.channel_id}")
                        continue
                    check.message(schemas.get(channel.schema_id), channel, record)
                elif isinstance(record, Footer):
                    complete = True
        except Exception as e:  # noqa: BLE001 - any failure here is the torn tail
            tail_error = f"{type(e).__name__}: {e}"
    return meta, complete, tail_error


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--truncated-ok", action="store_true",
                    help="read a file without footer up to its last complete chunk")
    ap.add_argument("--require", help="comma-separated topics that must have messages")
    args = ap.parse_args(argv)
    required = args.require.split(",") if args.require else REQUIRED
    check = Check()
    tail_error = None
    if has_footer(args.file):
        reader, complete = "seeking", True
        meta = read_seeking(args.file, check)
    elif args.truncated_ok:
        reader = "stream"
        meta, complete, tail_error = read_stream(args.file, check)
    else:
        reader, complete, meta = "none", False, {}
        check.errors.append("no footer/summary: the recording was not closed")
    for t in required:
        if t and check.counts.get(t, 0) == 0:
            check.errors.append(f"missing channel {t}")
    if "teleop" not in meta:
        check.errors.append("missing metadata record 'teleop'")
    print(json.dumps({
        "reader": reader,
        "complete": complete,
        "tail_error": tail_error,
        "counts": check.counts,
        "first_log_time_ns": check.first_ns,
        "last_log_time_ns": check.last_ns,
        "last_log_time_by_topic": check.last_by_topic,
        "joint_state_seq_gaps": check.seq_gaps,
        "metadata": meta.get("teleop", {}),
        "errors": check.errors,
    }))
    return 1 if check.errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
