#!/usr/bin/env python3
"""Whole-process CPU and RSS of the release site (embedded simulator, idle) vs the standalone
simulator, 20 s each after a 3 s start-up. Run from anywhere after `cargo build --release`."""
import subprocess, time, sys, os
BIN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "target", "release", "teleop-robot-site")
def measure(cmd, secs=20):
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(3)
    tck = os.sysconf('SC_CLK_TCK')
    def cpu():
        f = open(f'/proc/{p.pid}/stat').read().split(')')[1].split()
        return (int(f[11]) + int(f[12])) / tck
    def rss():
        for l in open(f'/proc/{p.pid}/status'):
            if l.startswith('VmRSS'): return int(l.split()[1]) / 1024
    c0, t0, mx = cpu(), time.time(), 0
    while time.time() - t0 < secs:
        time.sleep(1); mx = max(mx, rss())
    c1, t1, r = cpu(), time.time(), rss()
    p.terminate(); p.wait(10)
    return (c1 - c0) / (t1 - t0) * 100, r, mx
site = measure([BIN, '--listen', 'tcp/127.0.0.1:17611'])
sim = measure([BIN, 'sim', '--bind', '127.0.0.1:17612', '--r3', '127.0.0.1:17613'])
print(f"site (sim embedded, 286 Hz, idle): CPU {site[0]:.1f} % of one core, RSS end {site[1]:.1f} MB, max {site[2]:.1f} MB")
print(f"standalone simulator (baseline):   CPU {sim[0]:.1f} % of one core, RSS end {sim[1]:.1f} MB, max {sim[2]:.1f} MB")
print(f"ratio site/sim CPU {site[0]/max(sim[0],1e-9):.2f}, RSS {site[2]/max(sim[2],1e-9):.2f}")
