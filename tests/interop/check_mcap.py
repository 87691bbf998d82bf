"""Independent check of a Teleop recording with the Python `mcap` reader.

Reads every message, validates it against the JSON schema its channel declares, and checks that
the DESIGN §9 channels and the `teleop` metadata are present. Prints a JSON summary; exits
non-zero on any failure.

usage: check_mcap.py FILE.mcap
"""
import json
import sys

import jsonschema
from mcap.reader import make_reader

REQUIRED = ["/site/target", "/site/commanded", "/site/measured", "/site/joint_command",
            "/site/joint_states", "/site/wrench", "/site/status", "/operator/cmd"]


def main(path):
    counts, errors, schemas = {}, [], {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            if channel.message_encoding != "json":
                errors.append(f"{topic}: message encoding {channel.message_encoding}")
                continue
            if schema is None or schema.encoding != "jsonschema":
                errors.append(f"{topic}: no jsonschema schema")
                continue
            if schema.id not in schemas:
                schemas[schema.id] = json.loads(schema.data)
            try:
                msg = json.loads(message.data)
            except ValueError as e:
                errors.append(f"{topic}#{message.sequence}: not JSON: {e}")
                continue
            try:
                jsonschema.validate(msg, schemas[schema.id])
            except jsonschema.ValidationError as e:
                if len(errors) < 20:
                    errors.append(f"{topic}#{message.sequence}: {e.message}")
    for t in REQUIRED:
        if counts.get(t, 0) == 0:
            errors.append(f"missing channel {t}")
    if "teleop" not in meta:
        errors.append("missing metadata record 'teleop'")
    print(json.dumps({"counts": counts, "metadata": meta.get("teleop", {}), "errors": errors}))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
