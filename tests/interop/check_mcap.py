#!/usr/bin/env python3
"""Reads a gelstereo MCAP recording with the Python `mcap` + `mcap-ros2-support` readers and
with `rosbags`, and checks it against the ground truth of the recording it was made from.

    check_mcap.py FILE.mcap --recording DIR [--markers-topic /gelstereo/markers] [--tolerance-mm T]

Checks: every channel's `offered_qos_profiles` (both readers) as the live writers offer them;
the images, camera_info and overlay as the live topics carry them; profile ros2, schema encoding ros2msg, message encoding cdr; every ~/markers cloud
decodes (both readers) to the layout of the live topic and lies within the tolerance of a truth
frame; /diagnostics decodes with the pipeline's keys; /tf_static holds the sensor frame to both
optical frames (the standard optical rotation for the left one); the summary (footer, statistics)
is present, so the file was closed properly. Ends with 'mcap: N passed, N failed'.
"""
import argparse
import math
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from common import (DIAG_KEYS, Report, Sensor, Truth, check_camera_info, check_mono8,
                    check_overlay, check_points, decode_cloud, stamp_s)

# rosbag2's numbers: reliability 1 reliable, durability 1 transient local and 2 volatile.
QOS = {  # topic suffix: (reliability, durability, depth)
    "/tf_static": (1, 1, 1),
    "/diagnostics": (1, 2, 10),
    "/markers": (1, 2, 5),
    "/image_raw": (1, 2, 2),
    "/camera_info": (1, 2, 2),
    "/markers/image": (1, 2, 2),
}


def _assert(cond, msg):
    if not cond:
        raise AssertionError(msg)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--recording", required=True)
    ap.add_argument("--markers-topic", default="/gelstereo/markers")
    ap.add_argument("--tolerance-mm", type=float, default=0.01)
    ap.add_argument("--min-clouds", type=int, default=10)
    a = ap.parse_args()
    truth = Truth(a.recording)
    sensor = Sensor(a.recording)
    tol = a.tolerance_mm * 1e-3
    r = Report()
    by_topic = {}
    channels = {}

    def read_with_mcap():
        with open(a.file, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            header = reader.get_header()
            _assert(header.profile == "ros2", f"profile {header.profile!r}")
            summary = reader.get_summary()
            _assert(summary is not None and summary.statistics is not None,
                    "no summary: the file was not closed")
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                _assert(schema.encoding == "ros2msg", f"schema encoding {schema.encoding}")
                _assert(channel.message_encoding == "cdr", f"message encoding {channel.message_encoding}")
                by_topic.setdefault(channel.topic, []).append((schema.name, message, decoded))
            channels.update({c.topic: c for c in summary.channels.values()})
        return ", ".join(f"{t}: {len(v)}" for t, v in sorted(by_topic.items()))
    r.check("the Python mcap reader decodes every message", read_with_mcap)

    def markers():
        msgs = by_topic.get(a.markers_topic, [])
        _assert(len(msgs) >= a.min_clouds, f"{len(msgs)} clouds on {a.markers_topic}")
        worst, frames = 0.0, set()
        for name, message, m in msgs:
            _assert(name == "sensor_msgs/msg/PointCloud2", name)
            _assert(message.log_time == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                    "log time is not the capture stamp")
            pts = decode_cloud(m.fields, m.point_step, m.height, m.width, m.row_step,
                               m.is_bigendian, m.data)
            frame, err = check_points(pts, m.is_dense, truth, tol)
            worst, _ = max(worst, err), frames.add(frame)
        return f"{len(msgs)} clouds, {len(frames)} truth frames, worst {worst * 1e3:.5f} mm"
    r.check("clouds match the ground truth", markers)

    def diagnostics():
        msgs = by_topic.get("/diagnostics", [])
        _assert(msgs, "no /diagnostics")
        for name, _, m in msgs:
            _assert(name == "diagnostic_msgs/msg/DiagnosticArray", name)
            keys = {kv.key for s in m.status for kv in s.values}
            missing = [k for k in DIAG_KEYS if k not in keys]
            _assert(not missing, f"missing {missing}")
        return f"{len(msgs)} arrays"
    r.check("diagnostics decode with their keys", diagnostics)

    def tf_static():
        msgs = by_topic.get("/tf_static", [])
        _assert(len(msgs) == 1, f"{len(msgs)} /tf_static messages")
        ts = msgs[0][2].transforms
        kids = [t.child_frame_id for t in ts]
        _assert(kids == ["gelstereo_left_optical_frame", "gelstereo_right_optical_frame"], kids)
        _assert(all(t.header.frame_id == "gelstereo_sensor" for t in ts), "parent frame")
        q = ts[0].transform.rotation
        _assert(np.allclose([q.x, q.y, q.z, q.w], [-0.5, 0.5, -0.5, 0.5]), f"left rotation {q}")
        t = ts[1].transform.translation
        base = math.sqrt(t.x ** 2 + t.y ** 2 + t.z ** 2)
        _assert(0.001 < base < 0.2 and t.y < 0, f"right camera at {t} m")
        return f"baseline {base * 1e3:.2f} mm"
    r.check("/tf_static frames", tf_static)

    def qos_metadata():
        import yaml
        seen = []
        for topic, c in sorted(channels.items()):
            text = c.metadata.get("offered_qos_profiles")
            _assert(text, f"{topic}: no offered_qos_profiles")
            (q,) = yaml.safe_load(text)
            want = next(v for k, v in QOS.items() if topic.endswith(k))
            got = (q["reliability"], q["durability"], q["depth"])
            _assert(got == want and q["history"] == 1, f"{topic}: {q}")
            seen.append(topic)
        _assert(len(seen) == 8, f"channels {seen}")
        return f"{len(seen)} channels; /tf_static transient local, depth 1"
    r.check("mcap: every channel's offered_qos_profiles as the live writers'", qos_metadata)

    def images():
        base = a.markers_topic.rsplit("/", 1)[0]
        clouds = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                  for _, _, m in by_topic.get(a.markers_topic, [])}
        got = {}
        for side, name in enumerate(("left", "right")):
            imgs = by_topic.get(f"{base}/{name}/image_raw", [])
            infos = by_topic.get(f"{base}/{name}/camera_info", [])
            _assert(len(imgs) >= 3 and len(imgs) == len(infos),
                    f"{len(imgs)} {name} images, {len(infos)} camera_info")
            for (ty, msg, m), (_, _, info) in zip(imgs, infos):
                _assert(ty == "sensor_msgs/msg/Image", ty)
                check_mono8(m, sensor, f"gelstereo_{name}_optical_frame", side)
                _assert(msg.log_time in clouds, "an image's stamp is no cloud's")
                _assert(stamp_s(info.header) == stamp_s(m.header), "camera_info stamped otherwise")
            got[name] = infos
        base_m = check_camera_info(got["left"][-1][2], got["right"][-1][2], sensor,
                                   ("gelstereo_left_optical_frame", "gelstereo_right_optical_frame"))
        over = by_topic.get(f"{base}/markers/image", [])
        _assert(over, "no overlay")
        what = check_overlay(over[-1][2], "gelstereo_left_optical_frame")
        return (f"{len(got['left'])} pairs of images with camera_info (baseline "
                f"{base_m * 1e3:.3f} mm), {len(over)} overlays ({what})")
    r.check("images, camera_info and the overlay decode as the live topics", images)

    def rosbags_reads():
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
        n = 0
        with AnyReader([Path(a.file)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as rd:
            conns = [c for c in rd.connections if c.topic == a.markers_topic]
            _assert(conns, f"rosbags sees topics {[c.topic for c in rd.connections]}")
            for conn, _, raw in rd.messages(connections=conns):
                m = rd.deserialize(raw, conn.msgtype)
                pts = decode_cloud(m.fields, m.point_step, m.height, m.width, m.row_step,
                                   m.is_bigendian, m.data)
                check_points(pts, m.is_dense, truth, tol)
                n += 1
            nconn = len(rd.connections)
            for c in rd.connections:
                (q,) = c.ext.offered_qos_profiles
                want = next(v for k, v in QOS.items() if c.topic.endswith(k))
                got = (q.reliability.value, q.durability.value, q.depth)
                _assert(got == want, f"rosbags: {c.topic}: {q}")
            diag = [c for c in rd.connections if c.topic == "/diagnostics"]
            for conn, _, raw in rd.messages(connections=diag):
                rd.deserialize(raw, conn.msgtype)
        _assert(n == len(by_topic.get(a.markers_topic, [])), f"rosbags read {n} clouds")
        return f"{n} clouds; the QoS of {nconn} connections"
    r.check("rosbags reads and decodes the clouds, and each connection's QoS", rosbags_reads)

    sys.exit(r.finish("mcap"))


if __name__ == "__main__":
    main()
