"""An independent operator (Python eclipse-zenoh) pressing the tool onto the simulator's table.
Driven by tests/tests/site/contact_e2e.rs; the site runs with a table 10 mm below the tool.

usage: contact_operator.py ENDPOINT

"pat" (clock served, synced first) clutches in and ramps the target from its origin to 30 mm
straight down in 3 s, holds it there for 2.5 s still engaged, then clutches out. Measured by this
script from what the site publishes: every `site/wrench` sample (|force|, N), `site/ee_pose`
(`measured.p`), every status and event. Prints one JSON object; exits non-zero only when the
scenario could not run (no site, no lease).
"""
import json
import math
import sys
import time

from rogue_operator import PREFIX, RATE_HZ, Fail, Site, session_to, synced_operator


class ContactSite(Site):
    """`Site`, plus the wrench stream: (receive time, |force|)."""

    def __init__(self, session):
        super().__init__(session)
        self.wrench = []
        self.subs.append(session.declare_subscriber(f"{PREFIX}/site/wrench", self._on_wrench))

    def _on_wrench(self, s):
        w = json.loads(s.payload.to_bytes())
        f = math.sqrt(sum(v * v for v in w["force"]))
        with self.lock:
            self.wrench.append((time.monotonic(), f, w["frame"]))

    def forces_since(self, t0):
        with self.lock:
            return [f for (t, f, _) in self.wrench if t >= t0]


def press(session, site):
    site.wait("a first status and pose", lambda st: True)
    pat, reply = synced_operator(session, site, "pat")
    start = site.position()
    ramp_n, hold_n = int(3.0 * RATE_HZ), int(2.5 * RATE_HZ)
    lowest = start[2]
    t_settle = None
    engaged_while_pressing = []
    for k in range(ramp_n + hold_n):
        dz = -0.030 * min(1.0, k / ramp_n)
        pat.send(1, True, [0.0, 0.0, dz])
        if k == ramp_n + hold_n // 2:
            t_settle = time.monotonic()
        if k > ramp_n:
            st = site.status()
            engaged_while_pressing.append(st["state"] if st else None)
        p = site.position()
        if p is not None:
            lowest = min(lowest, p[2])
        time.sleep(1.0 / RATE_HZ)
    settled = site.forces_since(t_settle)
    status_pressing = site.status()
    end_pressing = site.position()
    for _ in range(5):
        pat.send(1, False, [0.0, 0.0, -0.030])
        time.sleep(1.0 / RATE_HZ)
    time.sleep(0.5)
    pat.stop_renewing()
    with site.lock:
        forces = [f for (_, f, _) in site.wrench]
        frames = sorted({fr for (_, _, fr) in site.wrench})
        events = list(site.events)
    return {
        "lease": reply,
        "start": start,
        "end_pressing": end_pressing,
        "lowest_z": lowest,
        "wrench_samples": len(forces),
        "frames": frames,
        "peak_force_n": max(forces) if forces else None,
        "settled_force_n": sum(settled) / len(settled) if settled else None,
        "settled_samples": len(settled),
        "states_while_pressing": sorted({s for s in engaged_while_pressing if s}),
        "status_pressing": status_pressing,
        "status_end": site.status(),
        "states": site.states(),
        "event_codes": [e.get("code") for e in events],
    }


def main(argv):
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    session = session_to(argv[1])
    site = ContactSite(session)
    try:
        result = press(session, site)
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
