#!/usr/bin/env python3
"""rclpy (Fast DDS, rmw_fastrtps_cpp) against a running gelstereo publisher.

    ros_interop.py --recording DIR [--tolerance-mm T] [--timeout S] -- PUBLISHER COMMAND...

Starts PUBLISHER COMMAND with `--ros-args -r __ns:=/interop -r __node:=tip` appended (as
`ros2 launch` would), then checks, each reported as PASS or FAIL:
- the node is discovered under its remapped name and namespace;
- ~/markers reaches a reliable subscriber (as RViz) and a best-effort one (sensor data QoS); the
  layout is x, y, z, dx, dy, dz (float32, m), id (uint32), little-endian, height 1; the frame id
  is the left optical frame; stamps are recent; NaN exactly for lost markers, is_dense to match;
  and every cloud's points lie within the tolerance of a ground-truth frame of DIR;
- the ~/markers writer is reliable and volatile, the /tf_static writer reliable and transient
  local, typed tf2_msgs/msg/TFMessage (the tf2_msgs wheel is not on PyPI, so its content is
  checked in the MCAP file instead, by check_mcap.py);
- /diagnostics carries the pipeline's status with its keys;
- ~/recalibrate and ~/reset_reference (std_srvs/Trigger) answer.
Ends with 'interop: N passed, N failed'; exit status 0 only if all passed.

Run it inside a network namespace with only loopback (DDS multicasts on every interface); it
refuses to start otherwise unless --allow-host-network is given.
"""
import argparse
import signal
import subprocess
import sys
import time

import rclpy
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import PointCloud2
from diagnostic_msgs.msg import DiagnosticArray
from std_srvs.srv import Trigger

from common import DIAG_KEYS, Report, Truth, check_points, decode_cloud, in_loopback_namespace

NS, NODE = "/interop", "tip"
FRAME_ID = "gelstereo_left_optical_frame"
CLOUDS = 20


def spin_until(node, done, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not done():
        rclpy.spin_once(node, timeout_sec=0.05)
    return done()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", required=True)
    ap.add_argument("--tolerance-mm", type=float, default=0.01,
                    help="largest distance of a published marker from the truth (default 0.01, "
                         "float32 rounding of the truth; a reconstructing daemon needs more)")
    ap.add_argument("--timeout", type=float, default=30.0, help="per check (s)")
    ap.add_argument("--allow-host-network", action="store_true")
    ap.add_argument("publisher", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = [c for c in a.publisher if c != "--"] if a.publisher[:1] == ["--"] else a.publisher
    if not cmd:
        ap.error("no publisher command")
    if not (in_loopback_namespace() or a.allow_host_network):
        sys.exit("ros_interop: not in a loopback-only network namespace (see .ci/run)")
    truth = Truth(a.recording)
    tol = a.tolerance_mm * 1e-3

    full = cmd + ["--ros-args", "-r", f"__ns:={NS}", "-r", f"__node:={NODE}"]
    print("publisher:", " ".join(full), flush=True)
    pub = subprocess.Popen(full)
    rclpy.init()
    node = rclpy.create_node("gelstereo_interop_test")
    r = Report()
    try:
        run(a, r, node, pub, truth, tol)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        if pub.poll() is None:
            pub.send_signal(signal.SIGTERM)
            try:
                pub.wait(10)
            except subprocess.TimeoutExpired:
                pub.kill()
                pub.wait()
        code = pub.returncode
    r.check("publisher exits cleanly on SIGTERM", lambda: _assert(code == 0, f"exit status {code}"))
    sys.exit(r.finish("interop"))


def _assert(cond, msg):
    if not cond:
        raise AssertionError(msg)


def run(a, r, node, pub, truth, tol):
    markers = f"{NS}/{NODE}/markers"
    reliable, best_effort, diags = [], [], []
    rel_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(PointCloud2, markers, reliable.append, rel_qos)
    node.create_subscription(PointCloud2, markers, best_effort.append, qos_profile_sensor_data)
    node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)

    def discovered():
        if not spin_until(node, lambda: (NODE, NS) in node.get_node_names_and_namespaces(),
                          a.timeout):
            raise AssertionError(f"nodes seen: {node.get_node_names_and_namespaces()}")
        return f"{NS}/{NODE}"
    r.check("node discovered under its --ros-args name", discovered)

    def clouds_arrive(lst, what):
        def f():
            if not spin_until(node, lambda: len(lst) >= CLOUDS or pub.poll() is not None, a.timeout):
                raise AssertionError(f"{len(lst)} of {CLOUDS} clouds in {a.timeout} s")
            _assert(len(lst) >= CLOUDS, f"publisher exited ({pub.returncode}) after {len(lst)} clouds")
            return f"{len(lst)} clouds"
        r.check(f"~/markers reaches a {what} subscriber", f)
    clouds_arrive(reliable, "reliable (RViz-like)")
    clouds_arrive(best_effort, "best-effort (sensor data QoS)")

    def layout_and_truth():
        _assert(len(reliable) >= CLOUDS, f"only {len(reliable)} clouds to check")
        frames, worst, lost = set(), 0.0, 0
        now = time.time()
        _assert(len(reliable) >= CLOUDS, f"only {len(reliable)} clouds to check")
        for m in reliable[:CLOUDS]:
            _assert(m.header.frame_id == FRAME_ID, f"frame_id {m.header.frame_id!r}")
            stamp = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            _assert(abs(now - stamp) < 60, f"stamp {stamp} is not the capture time (now {now})")
            pts = decode_cloud(m.fields, m.point_step, m.height, m.width, m.row_step,
                               m.is_bigendian, m.data)
            frame, err = check_points(pts, m.is_dense, truth, tol)
            frames.add(frame)
            worst = max(worst, err)
            lost += int((pts["x"] != pts["x"]).sum())
        return (f"{CLOUDS} clouds match truth frames {sorted(frames)[:6]}..., worst "
                f"{worst * 1e3:.5f} mm, {lost} lost points")
    r.check("clouds decode and match the ground truth", layout_and_truth)

    def stamps_increase():
        s = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in reliable]
        _assert(len(s) >= CLOUDS, f"only {len(s)} clouds")
        _assert(all(b > a_ for a_, b in zip(s, s[1:])), "stamps not increasing")
    r.check("stamps increase", stamps_increase)

    def writer_qos():
        info = node.get_publishers_info_by_topic(markers)
        _assert(len(info) == 1, f"{len(info)} publishers on {markers}")
        q = info[0].qos_profile
        _assert(q.reliability == ReliabilityPolicy.RELIABLE, f"markers reliability {q.reliability}")
        _assert(q.durability == DurabilityPolicy.VOLATILE, f"markers durability {q.durability}")
        _assert(info[0].topic_type == "sensor_msgs/msg/PointCloud2", info[0].topic_type)
        tf = [i for i in node.get_publishers_info_by_topic("/tf_static")
              if (i.node_name, i.node_namespace) == (NODE, NS)]
        _assert(tf, "no /tf_static publisher of the node")
        t = tf[0]
        _assert(t.topic_type == "tf2_msgs/msg/TFMessage", t.topic_type)
        _assert(t.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL,
                f"/tf_static durability {t.qos_profile.durability}")
        _assert(t.qos_profile.reliability == ReliabilityPolicy.RELIABLE,
                f"/tf_static reliability {t.qos_profile.reliability}")
        return "markers reliable+volatile, /tf_static reliable+transient local"
    r.check("writer QoS (markers, /tf_static)", writer_qos)

    def diagnostics():
        name = f"{NODE}: pipeline"
        mine = lambda: [s for d in diags for s in d.status if s.name == name]  # noqa: E731
        # The first arrays may come from the start-up (nothing published yet): wait for one
        # from the running pipeline.
        statuses = mine
        mine = lambda: [s for s in statuses()  # noqa: E731
                        if int({kv.key: kv.value for kv in s.values}
                               .get("frames published", "0")) > 0]
        if not spin_until(node, lambda: bool(mine()), max(a.timeout, 5.0)):
            raise AssertionError(f"no status named {name!r} from the running pipeline in "
                                 f"{len(diags)} arrays (last: {statuses()[-1:] or None})")
        s = mine()[-1]
        keys = {kv.key: kv.value for kv in s.values}
        missing = [k for k in DIAG_KEYS if k not in keys]
        _assert(not missing, f"missing keys {missing}")
        _assert(s.level in (b"\x00", b"\x01", b"\x02", 0, 1, 2), f"level {s.level!r}")
        _assert(int(keys["markers total"]) >= int(keys["markers tracked"]) > 0, str(keys))
        _assert(float(keys["frame rate (Hz)"]) > 0, f"frame rate {keys['frame rate (Hz)']}")
        _assert(keys.get("ros clouds dropped") == "0", f"ros clouds dropped {keys.get('ros clouds dropped')}")
        return f"level {s.level!r}, {keys['frame rate (Hz)']} Hz, p99 {keys['latency p99 (ms)']} ms"
    r.check("/diagnostics", diagnostics)

    for srv in ("recalibrate", "reset_reference"):
        def call(srv=srv):
            c = node.create_client(Trigger, f"{NS}/{NODE}/{srv}")
            _assert(c.wait_for_service(timeout_sec=a.timeout), "service not discovered")
            fut = c.call_async(Trigger.Request())
            spin_until(node, fut.done, max(a.timeout, 60.0))
            _assert(fut.done(), "no answer")
            res = fut.result()
            _assert(isinstance(res.success, bool) and res.message, f"answer {res}")
            return f"success={res.success}: {res.message}"
        r.check(f"~/{srv} answers", call)

    def still_publishing():
        n = len(reliable)
        _assert(spin_until(node, lambda: len(reliable) >= n + 5, a.timeout), "clouds stopped")
    r.check("clouds continue after the service calls", still_publishing)


if __name__ == "__main__":
    main()
