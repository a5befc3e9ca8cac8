#!/usr/bin/env python3
"""Where the daemon's DDS discovery goes, by ROS_AUTOMATIC_DISCOVERY_RANGE and
ROS_LOCALHOST_ONLY, watched on the wire.

    check_discovery.py -- DAEMON COMMAND...     # as root, in an empty network namespace

Builds, inside the namespace, a veth pair (gs0 10.213.0.1/24 <-> gs1 10.213.0.2/24) with the
multicast route on gs0, as a host with one Ethernet interface has. Then, for each setting, runs
DAEMON COMMAND (with `--ros-args -r __node:=discovery`) for a few seconds while raw packet
sockets count the RTPS datagrams (UDP whose payload starts with `RTPS`) that leave on gs0 (seen
arriving on its peer gs1) and on loopback:
- unset (SUBNET, the default): announcements on gs0 (the control: the capture sees them);
- LOCALHOST, and ROS_LOCALHOST_ONLY=1: RTPS on loopback, none on gs0;
- OFF: none anywhere.
Ends with 'discovery: N passed, N failed'.
"""
import os
import socket
import struct
import subprocess
import sys
import threading
import time

from common import Report

WATCH_S = 4.0
ETH_P_ALL = 0x0003


def sh(*cmd):
    subprocess.run(cmd, check=True)


def setup():
    sh("ip", "link", "set", "lo", "up")
    sh("ip", "link", "set", "lo", "multicast", "on")
    sh("ip", "link", "add", "gs0", "type", "veth", "peer", "name", "gs1")
    sh("ip", "addr", "add", "10.213.0.1/24", "dev", "gs0")
    sh("ip", "addr", "add", "10.213.0.2/24", "dev", "gs1")
    for d in ("gs0", "gs1"):
        sh("ip", "link", "set", d, "up")
        sh("ip", "link", "set", d, "multicast", "on")
    # Multicast leaves through the "Ethernet" interface, as on a host with one.
    sh("ip", "route", "add", "224.0.0.0/4", "dev", "gs0")


class Capture:
    """Counts RTPS datagrams received on one interface, with their destination ports."""

    def __init__(self, iface):
        self.iface = iface
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        self.sock.bind((iface, 0))
        self.sock.settimeout(0.2)
        self.counting = False
        self.rtps = []
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop:
            try:
                frame, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            # Only what arrives at this interface (on loopback each datagram shows twice:
            # outgoing and incoming).
            if addr[2] == socket.PACKET_OUTGOING or not self.counting:
                continue
            if len(frame) < 14 + 20 + 8 + 4 or frame[12:14] != b"\x08\x00":
                continue
            ip = frame[14:]
            ihl = (ip[0] & 0x0F) * 4
            if ip[9] != 17:
                continue
            dst = socket.inet_ntoa(ip[16:20])
            port = struct.unpack("!H", ip[ihl + 2:ihl + 4])[0]
            if ip[ihl + 8:ihl + 12] == b"RTPS":
                self.rtps.append((dst, port))

    def close(self):
        self.stop = True
        self.thread.join(1)
        self.sock.close()


def watch(cmd, env_extra, caps):
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY")}
    env.update(env_extra)
    for c in caps:
        c.rtps.clear()
        c.counting = True
    p = subprocess.Popen(cmd + ["--ros-args", "-r", "__node:=discovery"], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(WATCH_S)
    alive = p.poll() is None
    p.terminate()
    try:
        _, err = p.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
    for c in caps:
        c.counting = False
    if not alive:
        raise AssertionError(f"the daemon exited early ({p.returncode}): {err[-600:]}")
    return {c.iface: list(c.rtps) for c in caps}


def summary(pkts):
    dests = sorted({f"{d}:{p}" for d, p in pkts})
    return f"{len(pkts)} RTPS datagrams" + (f" to {', '.join(dests[:4])}" if dests else "")


def main():
    cmd = sys.argv[1:]
    if cmd[:1] == ["--"]:
        cmd = cmd[1:]
    if not cmd:
        sys.exit("usage: check_discovery.py -- DAEMON COMMAND...")
    names = sorted(n for _, n in socket.if_nameindex())
    if names != ["lo"]:
        sys.exit(f"check_discovery: needs an empty network namespace (interfaces: {names})")
    setup()
    wire, lo = Capture("gs1"), Capture("lo")
    r = Report()

    def subnet():
        seen = watch(cmd, {}, [wire, lo])
        _assert(seen["gs1"], "no RTPS on gs0 with the default range: the capture sees nothing")
        return f"gs0: {summary(seen['gs1'])}"
    r.check("SUBNET (unset): discovery leaves on the Ethernet interface (the control)", subnet)

    for env in ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}, {"ROS_LOCALHOST_ONLY": "1"}):
        def localhost(env=env):
            seen = watch(cmd, env, [wire, lo])
            _assert(not seen["gs1"], f"gs0: {summary(seen['gs1'])}")
            _assert(seen["lo"], "nothing on loopback either")
            return f"gs0: nothing; lo: {summary(seen['lo'])}"
        k, v = next(iter(env.items()))
        r.check(f"{k}={v}: discovery stays on loopback", localhost)

    def off():
        seen = watch(cmd, {"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}, [wire, lo])
        _assert(not seen["gs1"] and not seen["lo"],
                f"gs0: {summary(seen['gs1'])}; lo: {summary(seen['lo'])}")
        return "nothing on gs0 or loopback"
    r.check("ROS_AUTOMATIC_DISCOVERY_RANGE=OFF: no discovery traffic at all", off)
    wire.close()
    lo.close()
    sys.exit(r.finish("discovery"))


def _assert(cond, msg):
    if not cond:
        raise AssertionError(msg)


if __name__ == "__main__":
    main()
