"""Independent camera client: Python eclipse-zenoh receives a site camera's access units with their
JSON attachment, PyAV (FFmpeg's H.264 decoder) decodes them, and the capture-time code is read
back from the decoded pixels (docs/CONTRACT.md §4, §6.5).

usage: camera_client.py ENDPOINT CELL NAME SECONDS [--keyframe] [--mcap FILE]
Live (default): subscribes to teleop/CELL/site/camera/NAME for SECONDS; with --keyframe it asks
the keyframe queryable once, halfway.
With --mcap FILE: reads /camera/NAME (foxglove.CompressedVideo) from a recording instead.
Prints one JSON object; exits non-zero on an error it can name.
"""
import base64
import json
import statistics
import sys
import threading
import time

import av
import numpy as np

MAGIC = 0xA5


def read_code(y):
    """The capture time stamped in the top two rows of 40 blocks, or None."""
    h, w = y.shape
    b = w // 40
    if b < 4 or h < 2 * b:
        return None
    m = b // 4
    bits = []
    for row in range(2):
        for col in range(40):
            block = y[row * b + m:(row + 1) * b - m, col * b + m:(col + 1) * b - m]
            bits.append(1 if block.mean() >= 128 else 0)

    def value(bs):
        v = 0
        for bit in bs:
            v = (v << 1) | bit
        return v

    if value(bits[0:8]) != MAGIC:
        return None
    t = (value(bits[8:40]) << 32) | value(bits[40:72])
    xor = 0
    for i in range(8):
        xor ^= (t >> (8 * i)) & 0xFF
    return t if value(bits[72:80]) == xor else None


class Decoder:
    def __init__(self):
        self.codec = av.CodecContext.create("h264", "r")
        self.decoded = 0
        self.matches = 0
        self.mismatches = []
        self.undecodable = 0
        self.sizes = set()

    def feed(self, au, t_ns):
        try:
            frames = self.codec.decode(av.Packet(au))
        except av.error.FFmpegError:
            self.undecodable += 1
            return
        for f in frames:
            self.decoded += 1
            self.sizes.add((f.width, f.height))
            code = read_code(f.to_ndarray(format="gray"))
            if code == t_ns:
                self.matches += 1
            elif len(self.mismatches) < 10:
                self.mismatches.append({"t_ns": t_ns, "code": code})


def live(endpoint, cell, name, seconds, ask_keyframe):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    key = f"teleop/{cell}/site/camera/{name}"
    samples, errors, lock = [], [], threading.Lock()

    def on_sample(s):
        now_ns = time.time_ns()
        try:
            att = json.loads(s.attachment.to_bytes()) if s.attachment is not None else None
        except ValueError as e:
            att = None
            with lock:
                errors.append(f"attachment is not JSON: {e}")
        with lock:
            samples.append((now_ns, str(s.encoding), bytes(s.payload.to_bytes()), att))

    session = zenoh.open(conf)
    sub = session.declare_subscriber(key, on_sample)
    keyframe_reply = None
    t0 = time.time()
    if ask_keyframe:
        time.sleep(seconds / 2)
        for r in session.get(f"{key}/keyframe", timeout=2.0):
            keyframe_reply = json.loads(r.ok.payload.to_bytes()) if r.ok else {"error": True}
        time.sleep(max(0.0, seconds - (time.time() - t0)))
    else:
        time.sleep(seconds)
    sub.undeclare()
    session.close()

    dec = Decoder()
    seqs, keyframes, delays_ms, encodings = [], 0, [], set()
    required = ["seq", "t_ns", "keyframe", "width", "height", "codec", "codec_string"]
    started = False
    for now_ns, enc, au, att in samples:
        encodings.add(enc)
        if att is None:
            errors.append("a sample without a JSON attachment")
            continue
        missing = [f for f in required if f not in att]
        if missing:
            errors.append(f"attachment lacks {missing}")
            continue
        seqs.append(att["seq"])
        keyframes += 1 if att["keyframe"] else 0
        delays_ms.append((now_ns - att["t_ns"]) / 1e6)
        started = started or att["keyframe"]
        if started:
            dec.feed(au, att["t_ns"])
    gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    span = (samples[-1][0] - samples[0][0]) / 1e9 if len(samples) > 1 else 0.0
    last = samples[-1][3] if samples and samples[-1][3] else {}
    return {
        "frames": len(samples),
        "keyframes": keyframes,
        "seq_gaps": gaps,
        "fps": (len(samples) - 1) / span if span > 0 else 0.0,
        "encodings": sorted(encodings),
        "codec": last.get("codec"),
        "codec_string": last.get("codec_string"),
        "decoded": dec.decoded,
        "undecodable": dec.undecodable,
        "code_matches": dec.matches,
        "code_mismatches": dec.mismatches,
        "sizes": sorted(dec.sizes),
        "capture_to_received_ms_p50": statistics.median(delays_ms) if delays_ms else None,
        "capture_to_received_ms_max": max(delays_ms) if delays_ms else None,
        "keyframe_reply": keyframe_reply,
        "stamps_ns": [a["t_ns"] for _, _, _, a in samples if a],
        "errors": errors[:20],
    }


def recorded(path, name):
    from mcap.reader import make_reader

    dec = Decoder()
    stamps, seqs, keyframes, errors = [], [], 0, []
    calibration = None
    started = False
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(
                topics=[f"/camera/{name}", f"/camera/{name}/calibration"]):
            msg = json.loads(message.data)
            if channel.topic.endswith("/calibration"):
                calibration = {"schema": schema.name, "K": msg.get("K"), "width": msg.get("width")}
                continue
            if schema.name != "foxglove.CompressedVideo" or msg.get("format") != "h264":
                errors.append(f"{channel.topic}: schema {schema.name} format {msg.get('format')}")
                continue
            t_ns = msg["timestamp"]["sec"] * 1_000_000_000 + msg["timestamp"]["nsec"]
            stamps.append(t_ns)
            seqs.append(msg.get("seq"))
            keyframes += 1 if msg.get("keyframe") else 0
            started = started or bool(msg.get("keyframe"))
            if started:
                dec.feed(base64.b64decode(msg["data"]), t_ns)
    gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if a is not None and b != a + 1)
    return {
        "frames": len(stamps),
        "keyframes": keyframes,
        "seq_gaps": gaps,
        "first_seq": seqs[0] if seqs else None,
        "stamps_ns": stamps,
        "decoded": dec.decoded,
        "undecodable": dec.undecodable,
        "code_matches": dec.matches,
        "code_mismatches": dec.mismatches,
        "sizes": sorted(dec.sizes),
        "calibration": calibration,
        "errors": errors[:20],
    }


def main(argv):
    if "--mcap" in argv:
        path = argv[argv.index("--mcap") + 1]
        out = recorded(path, argv[3])
    else:
        out = live(argv[1], argv[2], argv[3], float(argv[4]), "--keyframe" in argv)
    print(json.dumps(out))
    return 1 if out["errors"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
