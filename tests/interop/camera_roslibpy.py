#!/usr/bin/env python3
"""Independent rosbridge client of the operator's camera topics, written against roslibpy 2.1.

It subscribes to /camera/NAME/image/compressed (sensor_msgs/CompressedImage, what ROS#'s image
subscriber reads) and /camera/NAME/age_ms (std_msgs/Float64) for --duration seconds, checks each
image message (format "jpeg", header.frame_id "camera_NAME", data base64 of a JPEG: SOI at the
start, EOI at the end, a baseline or progressive frame header with the expected size), then
unsubscribes, waits --linger seconds still connected, and prints one JSON object:
{"images", "ages", "bad", "errors", "first_header", "sizes", "stamps_ns", "age_ms", "rate_hz"}.

Usage: python3 camera_roslibpy.py --port 9090 --camera sim --duration 3 --width 640 --height 480
"""

import argparse
import base64
import json
import struct
import sys
import threading
import time

import roslibpy


def jpeg_size(data: bytes):
    """(width, height) from the first SOF marker, or None."""
    if data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        length = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return (w, h)
        i += 2 + length
    return None


def stamp_ns(header) -> int:
    s = header.get("stamp", {})
    sec = s.get("sec", s.get("secs", 0))
    nsec = s.get("nanosec", s.get("nsecs", 0))
    return int(sec) * 1_000_000_000 + int(nsec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=9090)
    ap.add_argument("--camera", default="sim")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--linger", type=float, default=1.0, help="seconds connected after unsubscribing")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()

    result = {"images": 0, "ages": 0, "bad": 0, "errors": [], "first_header": None, "sizes": [],
              "stamps_ns": [], "age_ms": [], "rate_hz": None, "after_unsubscribe": 0}
    lock = threading.Lock()
    state = {"subscribed": True, "first_at": None, "last_at": None}

    ros = roslibpy.Ros(host=args.host, port=args.port)
    try:
        ros.run(timeout=10)
    except Exception as e:  # roslibpy raises a plain Exception on timeout
        result["errors"].append(f"connect failed: {e}")
        print(json.dumps(result))
        return 2

    def on_image(msg):
        now = time.monotonic()
        with lock:
            if not state["subscribed"]:
                result["after_unsubscribe"] += 1
                return
            result["images"] += 1
            if state["first_at"] is None:
                state["first_at"] = now
            state["last_at"] = now
            header = msg.get("header", {})
            if result["first_header"] is None:
                result["first_header"] = header
            try:
                data = base64.b64decode(msg["data"], validate=True)
            except Exception as e:
                result["bad"] += 1
                result["errors"].append(f"data is not base64: {e}")
                return
            size = jpeg_size(data)
            ok = (msg.get("format") == "jpeg" and header.get("frame_id") == f"camera_{args.camera}"
                  and size == (args.width, args.height))
            if not ok:
                result["bad"] += 1
                if len(result["errors"]) < 5:
                    result["errors"].append(f"bad image: format={msg.get('format')} frame_id={header.get('frame_id')} size={size}")
            result["sizes"].append(len(data))
            result["stamps_ns"].append(stamp_ns(header))

    def on_age(msg):
        with lock:
            if state["subscribed"]:
                result["ages"] += 1
                result["age_ms"].append(msg.get("data"))

    image = roslibpy.Topic(ros, f"/camera/{args.camera}/image/compressed", "sensor_msgs/CompressedImage")
    age = roslibpy.Topic(ros, f"/camera/{args.camera}/age_ms", "std_msgs/Float64")
    image.subscribe(on_image)
    age.subscribe(on_age)
    time.sleep(args.duration)
    image.unsubscribe()
    age.unsubscribe()
    with lock:
        state["subscribed"] = False
        if result["images"] >= 2:
            span = state["last_at"] - state["first_at"]
            if span > 0:
                result["rate_hz"] = (result["images"] - 1) / span
    time.sleep(args.linger)
    ros.close()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
