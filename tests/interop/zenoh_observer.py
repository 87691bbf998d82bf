"""Independent Zenoh observer (Python eclipse-zenoh): subscribes to teleop/** on a running site,
decodes every payload as JSON (a camera frame, the one binary payload, has a JSON attachment
instead and encoding video/h264) and checks the docs/CONTRACT.md §5 fields of each site key.

usage: zenoh_observer.py ENDPOINT SECONDS
Prints {"keys": {key: count}, "errors": [...]}; exits non-zero on failure.
"""
import json
import sys
import threading
import time

import zenoh

FIELDS = {
    "site/joint_states": ["t_ns", "seq", "name", "position", "velocity"],
    "site/ee_pose": ["t_ns", "frame", "measured", "target", "commanded"],
    "site/wrench": ["t_ns", "frame", "force", "torque"],
    "site/status": ["t_ns", "state", "filter", "lease", "fault", "latency_ms", "speed_scale",
                    "controller", "counters"],
}


def main(endpoint, seconds):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    keys, errors, lock = {}, [], threading.Lock()

    def on_sample(s):
        k = str(s.key_expr)
        if "/site/camera/" in k:
            try:
                att = json.loads(s.attachment.to_bytes()) if s.attachment is not None else None
            except ValueError as e:
                att = None
            with lock:
                keys[k] = keys.get(k, 0) + 1
                if str(s.encoding) != "video/h264" or not isinstance(att, dict) \
                        or not all(f in att for f in ("seq", "t_ns", "keyframe", "codec")):
                    errors.append(f"{k}: a camera frame needs encoding video/h264 and a JSON "
                                  f"attachment, got {s.encoding} / {att}")
            return
        try:
            msg = json.loads(s.payload.to_bytes())
        except ValueError as e:
            with lock:
                errors.append(f"{k}: not JSON: {e}")
            return
        with lock:
            keys[k] = keys.get(k, 0) + 1
            for suffix, fields in FIELDS.items():
                if k.endswith(suffix):
                    missing = [f for f in fields if f not in msg]
                    if missing:
                        errors.append(f"{k}: missing {missing}")

    session = zenoh.open(conf)
    sub = session.declare_subscriber("teleop/**", on_sample)
    time.sleep(seconds)
    sub.undeclare()
    session.close()
    with lock:
        for suffix in FIELDS:
            if not any(k.endswith(suffix) for k in keys):
                errors.append(f"no sample on */{suffix}")
        print(json.dumps({"keys": keys, "errors": errors[:20]}))
        return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], float(sys.argv[2])))
