"""Independent operators (Python eclipse-zenoh) that try a running site at its transitions.
Driven by tests/tests/site/site_e2e.rs; each scenario takes seconds.

usage: rogue_operator.py ENDPOINT SCENARIO [ARG]

  unsynced    "eve" declares liveliness, acquires and renews the lease, serves NO clock
              queryable, and sends engaged commands stamped 2 s in the past, a ramp to 30 mm.
  far_epoch   "frank" (clock served, synced first): epoch 1 ramps from the origin to 30 mm
              (the control); epoch 2 starts 200 mm from its origin; epoch 3 ramps from the
              origin again (the refusal ends only the far epoch).
  flood       "mallory" (no lease) publishes 60 KiB payloads on her cmd key for ARG seconds
              (default 10) at ARG2 Hz (500): half JSON commands padded with random base64, half
              random bytes (incompressible).
  estop       "grace" (synced) moves at 0.1 m/s; a reset query, then an e-stop; then the same
              epoch, a new epoch and a re-acquired lease try to move; then a reset after the
              e-stop, a new lease and a control epoch.

Positions are measured by this script from `site/ee_pose` (`measured.p`). Prints one JSON
object; exits non-zero only when the scenario could not run (no site, no lease).
"""
import base64
import json
import math
import os
import sys
import threading
import time

import zenoh

CELL = "cell1"
PREFIX = f"teleop/{CELL}"
RATE_HZ = 100.0


def session_to(endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


class Fail(Exception):
    pass


def dist(a, b):
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


class Site:
    """What the site publishes: the last measured pose, every status and event."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.pose = None
        self.statuses = []
        self.events = []
        self.subs = [
            session.declare_subscriber(f"{PREFIX}/site/ee_pose", self._on_pose),
            session.declare_subscriber(f"{PREFIX}/site/status", self._on_status),
            session.declare_subscriber(f"{PREFIX}/site/events", self._on_event),
        ]

    def _on_pose(self, s):
        p = json.loads(s.payload.to_bytes())["measured"]["p"]
        with self.lock:
            self.pose = p

    def _on_status(self, s):
        st = json.loads(s.payload.to_bytes())
        with self.lock:
            self.statuses.append(st)

    def _on_event(self, s):
        ev = json.loads(s.payload.to_bytes())
        with self.lock:
            self.events.append(ev)

    def position(self):
        with self.lock:
            return list(self.pose) if self.pose is not None else None

    def status(self):
        with self.lock:
            return self.statuses[-1] if self.statuses else None

    def states(self):
        """Distinct consecutive states seen so far."""
        out = []
        with self.lock:
            for s in self.statuses:
                if not out or out[-1] != s["state"]:
                    out.append(s["state"])
        return out

    def wait(self, what, pred, timeout_s=10.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            st = self.status()
            if self.position() is not None and st is not None and pred(st):
                return st
            time.sleep(0.02)
        raise Fail(f"timed out waiting for {what}; last status {self.status()}")

    def settle(self, seconds=0.4):
        """The measured position once the arm had `seconds` to come to rest."""
        time.sleep(seconds)
        return self.position()


class Operator:
    """An operator that speaks docs/CONTRACT.md §4-§5 itself: liveliness, lease, optional clock, cmds."""

    def __init__(self, session, op, serve_clock):
        self.session, self.op, self.seq = session, op, 0
        self.token = session.liveliness().declare_token(f"{PREFIX}/alive/operator/{op}")
        self.clock = None
        if serve_clock:
            self.clock = session.declare_queryable(f"{PREFIX}/operator/{op}/clock", self._on_clock)
        self.pub = session.declare_publisher(
            f"{PREFIX}/operator/{op}/cmd",
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        self.renewing = False
        self.renewer = None

    @staticmethod
    def _on_clock(q):
        q.reply(q.key_expr, json.dumps({"t_ns": time.time_ns()}))

    def lease(self, action):
        for r in self.session.get(f"{PREFIX}/site/lease?op={self.op};action={action}", timeout=3.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        return None

    def acquire(self):
        r = self.lease("acquire")
        if not r or not r.get("granted"):
            raise Fail(f"{self.op}: lease not granted: {r}")
        if self.renewer is None:
            self.renewing = True
            self.renewer = threading.Thread(target=self._renew, daemon=True)
            self.renewer.start()
        return r

    def _renew(self):
        while self.renewing:
            time.sleep(0.3)
            if self.renewing:
                self.lease("renew")

    def stop_renewing(self):
        self.renewing = False
        if self.renewer is not None:
            self.renewer.join()
            self.renewer = None

    def send(self, epoch, engaged, p, age_s=0.0):
        self.seq += 1
        cmd = {
            "op": self.op,
            "seq": self.seq,
            "t_ns": time.time_ns() - int(age_s * 1e9),
            "epoch": epoch,
            "engaged": engaged,
            "delta": {"p": list(p), "r": [0.0, 0.0, 0.0]},
        }
        self.pub.put(json.dumps(cmd))

    def stream(self, epoch, deltas, age_s=0.0, release=5):
        """Sends `deltas` (x, m) engaged at RATE_HZ, then `release` clutch-out commands."""
        n = 0
        for x in deltas:
            self.send(epoch, True, [x, 0.0, 0.0], age_s)
            n += 1
            time.sleep(1.0 / RATE_HZ)
        for _ in range(release):
            self.send(epoch, False, [deltas[-1] if deltas else 0.0, 0.0, 0.0], age_s)
            time.sleep(1.0 / RATE_HZ)
        return n


def ramp(to_m, ramp_n, hold_n):
    return [to_m * min(1.0, k / ramp_n) for k in range(ramp_n + 1)] + [to_m] * hold_n


def lease_holder(st):
    return (st.get("lease") or {}).get("holder")


def unsynced(session, site, _args):
    site.wait("a first status and pose", lambda st: True)
    start = site.position()
    eve = Operator(session, "eve", serve_clock=False)
    reply = eve.acquire()
    # The site tries to sync the holder's clock at 4 Hz; nothing answers.
    time.sleep(0.8)
    sent = eve.stream(1, ramp(0.03, 100, 60), age_s=2.0)
    end = site.settle()
    st = site.status()
    eve.stop_renewing()
    return {"start": start, "end": end, "moved_m": dist(start, end), "sent": sent,
            "lease": reply, "status": st, "states": site.states()}


def synced_operator(session, site, op):
    o = Operator(session, op, serve_clock=True)
    reply = o.acquire()
    site.wait(f"{op} holding the lease, clock synced",
              lambda st: lease_holder(st) == op and st.get("clock_synced"))
    return o, reply


def far_epoch(session, site, _args):
    site.wait("a first status and pose", lambda st: True)
    frank, reply = synced_operator(session, site, "frank")
    # Epoch 1, the control: a ramp from the origin to 30 mm moves the arm.
    start = site.position()
    frank.stream(1, ramp(0.03, 100, 60))
    after_control = site.settle()
    # Epoch 2 starts 200 mm from its origin.
    sent_far = frank.stream(2, [0.2] * 100)
    after_far = site.settle()
    status_far = site.status()
    # Epoch 3 ramps from the origin again: the refusal ended only epoch 2.
    sent_proper = frank.stream(3, ramp(0.03, 100, 60))
    after_proper = site.settle()
    frank.stop_renewing()
    with site.lock:
        events = [e for e in site.events if e.get("op") == "frank" or "epoch" in e.get("code", "")]
    return {"start": start, "after_control": after_control, "after_far": after_far,
            "after_proper": after_proper, "moved_control_m": dist(start, after_control),
            "moved_far_m": dist(after_control, after_far),
            "moved_proper_m": dist(after_far, after_proper),
            "sent_far": sent_far, "sent_proper": sent_proper, "lease": reply,
            "status_far": status_far, "status_end": site.status(), "events": events,
            "states": site.states()}


def flood(session, _site, args):
    seconds = float(args[0]) if args else 10.0
    rate_hz = float(args[1]) if len(args) > 1 else 500.0
    size = 60 * 1024
    pub = session.declare_publisher(f"{PREFIX}/operator/mallory/cmd",
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    sent = {"json": 0, "junk": 0}
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        k += 1
        # Incompressible, so the recorder's LZ4 cannot make the flood small.
        if k % 2:
            head = json.dumps({"op": "mallory", "seq": k, "t_ns": time.time_ns(), "epoch": 1,
                               "engaged": True,
                               "delta": {"p": [0.0, 0.0, 0.2], "r": [0.0, 0.0, 0.0]},
                               "pad": ""}).encode()
            pad = base64.b64encode(os.urandom(size))[: size - len(head)]
            pub.put(head[:-2] + pad + b'"}')
            sent["json"] += 1
        else:
            pub.put(os.urandom(size))
            sent["junk"] += 1
        # Paced to rate_hz on average (bursts catch up).
        lag = t0 + k / rate_hz - time.monotonic()
        if lag > 0:
            time.sleep(lag)
    return {"sent": sent["json"] + sent["junk"], "sent_json": sent["json"],
            "sent_junk": sent["junk"], "payload_bytes": size, "seconds": seconds}


def estop(session, site, _args):
    site.wait("a first status and pose", lambda st: True)
    grace, reply = synced_operator(session, site, "grace")
    estop_pub = session.declare_publisher(f"{PREFIX}/estop",
                                          congestion_control=zenoh.CongestionControl.BLOCK,
                                          priority=zenoh.Priority.REAL_TIME)
    out = {"lease": reply, "start": site.position()}
    # A reset requested *before* the e-stop must not clear it.
    out["early_reset"] = [json.loads(r.ok.payload.to_bytes())
                          for r in session.get(f"{PREFIX}/site/reset?by=grace-early", timeout=3.0)
                          if r.ok is not None]
    time.sleep(0.2)
    # Epoch 1: 0.1 m/s in x for 0.6 s; the e-stop lands mid-motion; the stream goes on 0.6 s.
    v = 0.1
    n_move, n_after = 60, 60
    at_estop = None
    for k in range(n_move + n_after):
        if k == n_move:
            at_estop = site.position()
            estop_pub.put(json.dumps({"source": "grace", "reason": "rogue_operator.py",
                                      "t_ns": time.time_ns()}))
        grace.send(1, True, [v * k / RATE_HZ, 0.0, 0.0])
        time.sleep(1.0 / RATE_HZ)
    site.wait("estop", lambda st: st["state"] == "estop")
    stopped = site.settle()
    out.update({"at_estop": at_estop, "stopped": stopped,
                "braking_m": dist(at_estop, stopped), "status_estop": site.status()})
    # The same epoch, a new epoch, and a re-acquired lease: none may move the arm.
    grace.stream(1, [v * (n_move + n_after + k) / RATE_HZ for k in range(50)])
    out["after_same_epoch"] = site.settle()
    grace.stream(2, ramp(0.03, 50, 30))
    out["after_new_epoch"] = site.settle()
    grace.stop_renewing()
    grace.lease("release")
    out["reacquire"] = grace.lease("acquire")
    if out["reacquire"] and out["reacquire"].get("granted"):
        grace.acquire()
    grace.stream(3, ramp(0.03, 50, 30))
    out["after_reacquired_lease"] = site.settle()
    out["status_before_reset"] = site.status()
    out["moved_while_estopped_m"] = max(
        dist(stopped, out[k]) for k in ("after_same_epoch", "after_new_epoch", "after_reacquired_lease"))
    # A reset issued after the e-stop: the site comes up idle, nothing moves by itself.
    out["reset"] = [json.loads(r.ok.payload.to_bytes())
                    for r in session.get(f"{PREFIX}/site/reset?by=grace", timeout=3.0)
                    if r.ok is not None]
    site.wait("idle after the reset", lambda st: st["state"] == "idle")
    out["after_reset"] = site.settle()
    grace.stop_renewing()
    out["lease_after_reset"] = grace.acquire()
    site.wait("grace holding the lease again, synced",
              lambda st: lease_holder(st) == "grace" and st.get("clock_synced"))
    before_control = site.position()
    grace.stream(4, ramp(0.03, 100, 60))
    out["after_control"] = site.settle()
    out["moved_control_m"] = dist(before_control, out["after_control"])
    grace.stop_renewing()
    out["states"] = site.states()
    return out


SCENARIOS = {"unsynced": unsynced, "far_epoch": far_epoch, "flood": flood, "estop": estop}


def main(argv):
    if len(argv) < 3 or argv[2] not in SCENARIOS:
        print(__doc__, file=sys.stderr)
        return 2
    session = session_to(argv[1])
    site = Site(session)
    try:
        result = SCENARIOS[argv[2]](session, site, argv[3:])
    except Fail as e:
        print(json.dumps({"error": str(e), "states": site.states()}))
        return 1
    finally:
        for s in site.subs:
            s.undeclare()
    print(json.dumps(result))
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
