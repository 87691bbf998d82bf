#!/usr/bin/env python3
"""Independent rosbridge client for teleop-operator, written against roslibpy 2.1.

What it does, in order:
  1. connects to ws://HOST:PORT (the operator's rosbridge server);
  2. subscribes to /joint_states, /wrench and /teleop/status;
  3. calls /rosapi/get_param for robot_description (unless --no-urdf);
  4. advertises /teleop/target_pose (geometry_msgs/PoseStamped, ROS 1 header as roslibpy
     builds it) and /teleop/engage (std_msgs/Bool), engages, publishes a slow sideways
     motion of the virtual end-effector copy at --rate Hz for --duration s, disengages;
  5. prints one JSON object with what it received and exits 0, or exits non-zero if the
     connection failed, the URDF call failed, or a topic named in --expect got nothing.

roslibpy refuses binary WebSocket frames, so a passing run also shows the server sends text.

Usage (the robot-site end-to-end tests run it against a live site + operator):
  python3 roslibpy_client.py --port 9090 --duration 3 --expect joint_states,wrench
"""

import argparse
import json
import math
import sys
import threading
import time

import roslibpy


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=9090)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds of engaged motion")
    ap.add_argument("--rate", type=float, default=90.0, help="target pose rate, Hz")
    ap.add_argument("--start", default="0.5,0.0,0.4", help="start position x,y,z in the base frame, m")
    ap.add_argument("--amplitude", type=float, default=0.02, help="sideways motion amplitude, m")
    ap.add_argument("--expect", default="joint_states", help="comma list of joint_states,wrench,status that must arrive")
    ap.add_argument("--no-urdf", action="store_true", help="skip the robot_description call")
    ap.add_argument("--connect-timeout", type=float, default=10.0)
    args = ap.parse_args()

    result = {"connected": False, "published": 0, "received": {}, "first": {}, "last_status": None,
              "robot_description_len": None, "errors": []}
    lock = threading.Lock()

    ros = roslibpy.Ros(host=args.host, port=args.port)
    try:
        ros.run(timeout=args.connect_timeout)
    except Exception as e:  # roslibpy raises a plain Exception on timeout
        result["errors"].append(f"connect failed: {e}")
        print(json.dumps(result))
        return 2
    result["connected"] = ros.is_connected

    def collector(name):
        def cb(msg):
            with lock:
                result["received"][name] = result["received"].get(name, 0) + 1
                result["first"].setdefault(name, msg)
                if name == "status":
                    try:
                        result["last_status"] = json.loads(msg.get("data", "null"))
                    except ValueError as e:
                        result["errors"].append(f"status is not JSON: {e}")
        return cb

    subs = [
        roslibpy.Topic(ros, "/joint_states", "sensor_msgs/JointState", queue_length=1),
        roslibpy.Topic(ros, "/wrench", "geometry_msgs/WrenchStamped", queue_length=1),
        roslibpy.Topic(ros, "/teleop/status", "std_msgs/String", queue_length=1),
    ]
    for topic, name in zip(subs, ["joint_states", "wrench", "status"]):
        topic.subscribe(collector(name))

    ok = True
    if not args.no_urdf:
        try:
            srv = roslibpy.Service(ros, "/rosapi/get_param", "rosapi/GetParam")
            resp = srv.call(roslibpy.ServiceRequest({"name": "robot_description", "default": ""}), timeout=10)
            urdf = json.loads(resp["value"])
            result["robot_description_len"] = len(urdf)
            if "<robot" not in urdf:
                result["errors"].append("robot_description does not look like URDF")
                ok = False
        except Exception as e:
            result["errors"].append(f"get_param robot_description failed: {e}")
            ok = False

    target = roslibpy.Topic(ros, "/teleop/target_pose", "geometry_msgs/PoseStamped")
    engage = roslibpy.Topic(ros, "/teleop/engage", "std_msgs/Bool")
    target.advertise()
    engage.advertise()
    x0, y0, z0 = (float(v) for v in args.start.split(","))

    def pose_msg(t):
        now = time.time()
        secs = int(now)
        return roslibpy.Message({
            "header": {"seq": result["published"], "stamp": {"secs": secs, "nsecs": int((now - secs) * 1e9)},
                       "frame_id": "base"},
            "pose": {"position": {"x": x0, "y": y0 + args.amplitude * math.sin(2 * math.pi * 0.25 * t), "z": z0},
                     # Tool pointing down: 180° about y.
                     "orientation": {"x": 0.0, "y": 1.0, "z": 0.0, "w": 0.0}},
        })

    period = 1.0 / args.rate
    target.publish(pose_msg(0.0))
    engage.publish(roslibpy.Message({"data": True}))
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < args.duration:
        target.publish(pose_msg(t))
        result["published"] += 1
        time.sleep(period)
    engage.publish(roslibpy.Message({"data": False}))
    time.sleep(0.5)

    for topic in subs:
        topic.unsubscribe()
    target.unadvertise()
    engage.unadvertise()
    with lock:
        for name in filter(None, args.expect.split(",")):
            if result["received"].get(name, 0) == 0:
                result["errors"].append(f"nothing received on {name}")
                ok = False
        print(json.dumps(result))
    ros.terminate()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
