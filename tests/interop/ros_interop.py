#!/usr/bin/env python3
"""rclpy (Fast DDS, rmw_fastrtps_cpp) against two gelstereo daemons in one network namespace.

    ros_interop.py --recording PRESS --rest-recording REST --work DIR [--tolerance-mm T]
                   [--timeout S] [--basic] -- PUBLISHER COMMAND...

- **A**: PUBLISHER COMMAND with `--ros-args -r __ns:=/interop -r __node:=tip` appended (as
  `ros2 launch` would); by default run.sh's daemon replaying PRESS in a loop.
- **B** (not with `--basic`, which checks only what any publisher of ~/markers must do): the
  daemon replaying a copy of REST in a loop with one frame truncated, started through
  `launch/gelstereo.launch.py` by `ros2_launch.py` (the real `launch`) as a robotics engineer
  would: namespace /hand, node thumb, a parameter file, `ros_args:="-p image_rate_hz:=5 -r
  markers:=/hand/thumb/points"`, and a fake systemd `NOTIFY_SOCKET`.

Checked, each reported as PASS or FAIL:
- A: discovered under its remapped name; ~/markers reaches a reliable and a best-effort
  subscriber, with the cloud layout, frame id, stamps, NaN for lost markers and every cloud
  within the tolerance of a ground-truth frame of PRESS; the writers' QoS; /diagnostics; both
  services answer; the images (mono8, exactly the recording's pixels, the clouds' stamps and
  frames), camera_info as the configuration says (K, D, R, the baseline from P), the overlay
  (rgb8), each at its default rate;
- B: `-p` above the parameter file above the TOML (image_rate_hz 5 from `-p` over the file's
  7, at 5 Hz; markers_image_rate_hz 2 and gate.min_markers 40 from the file; the markers writer
  transient local); ~/markers remapped to /hand/thumb/points, and nothing left on the old name;
  parameters listed, described, read and set (a frame id set at run time reaches the clouds and
  /parameter_events; read-only, undeclared and mistyped ones refused; use_sim_time set at run
  time stamps the clouds on a /clock publisher's time); READY=1 only after the
  first published cloud (the clouds are kept for late subscribers, so the first one is seen);
  a second ~/recalibrate refused while the first runs, both answered within service_timeout_s;
  the truncated frame's warning on /rosout under the node's logger name, and info records from
  the start-up of both;
- both: distinct diagnostics names and frame ids; each exits 0 on SIGTERM / SIGINT (through
  launch).
Ends with 'interop: N passed, N failed'; exit status 0 only if all passed.

Run it inside a network namespace with only loopback (DDS multicasts on every interface); it
refuses to start otherwise unless --allow-host-network is given.
"""
import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rcl_interfaces.msg import Log, ParameterEvent
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from diagnostic_msgs.msg import DiagnosticArray
from std_srvs.srv import Trigger

from common import (DIAG_KEYS, Report, Sensor, Truth, check_camera_info, check_mono8,
                    check_overlay, check_points, decode_cloud, in_loopback_namespace, rate_hz,
                    stamp_s)

ROOT = Path(__file__).resolve().parents[2]
NS, NODE = "/interop", "tip"
A = f"{NS}/{NODE}"
B = "/hand/thumb"
B_POINTS = "/hand/thumb/points"
CLOUDS = 20
# B's parameter file: image_rate_hz is overridden by -p; the rest take effect.
B_PARAMS = """\
/hand/thumb:
  ros__parameters:
    image_rate_hz: 7.0
    markers_image_rate_hz: 2.0
    durability: transient_local
    depth: 100
    gate:
      min_markers: 40
"""
B_ROS_ARGS = "-p image_rate_hz:=5 -r markers:=/hand/thumb/points"
# The frame of B's rest recording that is truncated (after the start-up's rest frames).
TRUNCATED = 20


def _assert(cond, msg):
    if not cond:
        raise AssertionError(msg)


def limited(rate, limit, what):
    """A rate-limited topic: never above the limit (frames come at the camera's rate, so the
    limit is met to within one frame interval: 10%), and flowing. The lower bound is loose: on
    a loaded machine the Python subscriber falls behind the images (several MB/s)."""
    _assert(rate <= limit / 0.9 + 0.1, f"{rate:.2f} Hz is above the limit {limit} Hz ({what})")
    _assert(rate >= 0.25 * limit, f"{rate:.2f} Hz: hardly any images at the limit {limit} Hz ({what})")


def spin_until(node, done, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not done():
        rclpy.spin_once(node, timeout_sec=0.05)
    return done()


def wait_future(node, fut, timeout):
    spin_until(node, fut.done, timeout)
    _assert(fut.done(), f"no answer in {timeout} s")
    return fut.result()


class Notify:
    """A fake systemd: NOTIFY_SOCKET, every datagram with its arrival time."""

    def __init__(self, path):
        self.path = str(path)
        Path(self.path).unlink(missing_ok=True)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages = []
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            self.messages.append((time.time(), data.decode(errors="replace")))

    def ready_at(self):
        return next((t for t, m in self.messages if "READY=1" in m.split("\n")), None)

    def close(self):
        self.stop = True
        self.thread.join(1)
        self.sock.close()
        Path(self.path).unlink(missing_ok=True)


def stop(proc, sig, name):
    """Signals a process and waits for it; its exit status (killed after 15 s)."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            print(f"{name} did not stop in 15 s: killed", flush=True)
            proc.kill()
            proc.wait()
    return proc.returncode


def prepare_b(a, work):
    """B's recording (REST with one frame truncated), configuration and parameter file."""
    work = work.resolve()
    rec = work / "rest-truncated"
    shutil.rmtree(rec, ignore_errors=True)
    shutil.copytree(a.rest_recording, rec)
    png = rec / "frames" / f"{TRUNCATED:06d}_left.png"
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    config = work / "thumb.toml"
    config.write_text(f'calibration_file = "{work / "thumb-calibration.json"}"\n'
                      f'[source]\nkind = "replay"\npath = "{rec}"\nloop = true\n')
    params = work / "thumb.yaml"
    params.write_text(B_PARAMS)
    return config, params


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", required=True)
    ap.add_argument("--rest-recording")
    ap.add_argument("--work", help="a folder for B's files (default: a temporary one)")
    ap.add_argument("--tolerance-mm", type=float, default=0.01,
                    help="largest distance of a published marker from the truth (default 0.01, "
                         "float32 rounding of the truth; a reconstructing daemon needs more)")
    ap.add_argument("--timeout", type=float, default=30.0, help="per check (s)")
    ap.add_argument("--basic", action="store_true",
                    help="only A's ~/markers, QoS, diagnostics and services (any publisher)")
    ap.add_argument("--allow-host-network", action="store_true")
    ap.add_argument("publisher", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.publisher[1:] if a.publisher[:1] == ["--"] else a.publisher
    if not cmd:
        ap.error("no publisher command")
    if not a.basic and not a.rest_recording:
        ap.error("--rest-recording is needed for the second daemon (or --basic)")
    if not (in_loopback_namespace() or a.allow_host_network):
        sys.exit("ros_interop: not in a loopback-only network namespace (see .ci/run)")
    truth = Truth(a.recording)
    # Absolute: the configuration's paths are read relative to its own folder.
    work = Path(a.work or "/tmp/gelstereo-interop").resolve()
    work.mkdir(parents=True, exist_ok=True)

    # Socket buffers large enough for the images (tests/interop/fastdds.xml), as users of any
    # camera driver over Fast DDS configure them (README, "Images").
    for var in ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        os.environ.setdefault(var, str(ROOT / "tests/interop/fastdds.xml"))
    rclpy.init()
    node = rclpy.create_node("gelstereo_interop_test")
    t = Topics(node, a.basic)
    full = cmd + ["--ros-args", "-r", f"__ns:={NS}", "-r", f"__node:={NODE}"]
    print("A:", " ".join(full), flush=True)
    pub = subprocess.Popen(full)
    launcher, notify = None, None
    if not a.basic:
        config, params = prepare_b(a, work)
        notify = Notify(work / "notify.sock")
        gelstereo = Path(cmd[0]).resolve()
        launch_cmd = [sys.executable, str(ROOT / "tests/interop/ros2_launch.py"),
                      str(ROOT / "launch/gelstereo.launch.py"), f"executable:={gelstereo}",
                      f"config:={config}", "namespace:=/hand", "node:=thumb",
                      f"params_file:={params}", f"ros_args:={B_ROS_ARGS}"]
        print("B:", " ".join(launch_cmd), flush=True)
        launcher = subprocess.Popen(launch_cmd, env={**os.environ, "NOTIFY_SOCKET": notify.path},
                                    start_new_session=True)
    r = Report()
    try:
        run_a(a, r, node, t, pub, truth)
        if not a.basic:
            run_b(a, r, node, t, launcher, notify)
            run_both(a, r, node, t)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        code_a = stop(pub, signal.SIGTERM, "A")
        # As Ctrl-C on `ros2 launch`: launch sends SIGINT to the daemon and waits for it.
        code_b = stop(launcher, signal.SIGINT, "B (launch)") if launcher else 0
        if notify:
            notify.close()
    r.check("A exits cleanly on SIGTERM", lambda: _assert(code_a == 0, f"exit status {code_a}"))
    if launcher:
        r.check("B exits cleanly when its launch is interrupted",
                lambda: _assert(code_b == 0, f"launch exit status {code_b}"))
    sys.exit(r.finish("interop"))


class Topics:
    """Every subscription of the test, collecting messages while the test spins."""

    def __init__(self, node, basic):
        rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
        # What a late rqt_console or a subscriber that wants a transient-local writer's history
        # asks for.
        latched = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             history=HistoryPolicy.KEEP_LAST)
        self.lists = {}

        def sub(key, ty, topic, qos):
            self.lists[key] = []
            node.create_subscription(ty, topic, lambda m, k=key: self.lists[k].append(
                (time.time(), m)), qos)
        sub("a", PointCloud2, f"{A}/markers", rel)
        sub("a_be", PointCloud2, f"{A}/markers", qos_profile_sensor_data)
        sub("diag", DiagnosticArray, "/diagnostics", rel)
        if basic:
            return
        for side in ("left", "right"):
            sub(f"a_{side}", Image, f"{A}/{side}/image_raw", rel)
            sub(f"a_{side}_info", CameraInfo, f"{A}/{side}/camera_info", rel)
        sub("a_overlay", Image, f"{A}/markers/image", rel)
        # Every cloud, for the images' stamps (the RViz-like reader above keeps 10, and the
        # test does not always spin fast enough for that).
        sub("a_all", PointCloud2, f"{A}/markers", QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST))
        sub("b", PointCloud2, B_POINTS, latched)
        sub("b_left", Image, f"{B}/left/image_raw", rel)
        sub("b_overlay", Image, f"{B}/markers/image", rel)
        sub("rosout", Log, "/rosout", latched)
        sub("events", ParameterEvent, "/parameter_events", rel)

    def __getitem__(self, key):
        """The messages (without arrival times)."""
        return [m for _, m in self.lists[key]]

    def timed(self, key):
        return self.lists[key]


def run_a(a, r, node, t, pub, truth):
    markers = f"{A}/markers"

    def discovered():
        if not spin_until(node, lambda: (NODE, NS) in node.get_node_names_and_namespaces(),
                          a.timeout):
            raise AssertionError(f"nodes seen: {node.get_node_names_and_namespaces()}")
        return A
    r.check("A: node discovered under its --ros-args name", discovered)

    for key, what in (("a", "reliable (RViz-like)"), ("a_be", "best-effort (sensor data QoS)")):
        def arrive(key=key):
            lst = t.timed(key)
            if not spin_until(node, lambda: len(lst) >= CLOUDS or pub.poll() is not None, a.timeout):
                raise AssertionError(f"{len(lst)} of {CLOUDS} clouds in {a.timeout} s")
            _assert(len(lst) >= CLOUDS, f"publisher exited ({pub.returncode}) after {len(lst)} clouds")
            return f"{len(lst)} clouds"
        r.check(f"A: ~/markers reaches a {what} subscriber", arrive)

    def layout_and_truth():
        clouds = t["a"][:CLOUDS]
        _assert(len(clouds) >= CLOUDS, f"only {len(clouds)} clouds to check")
        frames, worst, lost = set(), 0.0, 0
        now = time.time()
        for m in clouds:
            _assert(m.header.frame_id == "interop_tip_left_optical_frame",
                    f"frame_id {m.header.frame_id!r} (the default derives from /interop/tip)")
            _assert(abs(now - stamp_s(m.header)) < 60,
                    f"stamp {stamp_s(m.header)} is not the capture time (now {now})")
            pts = decode_cloud(m.fields, m.point_step, m.height, m.width, m.row_step,
                               m.is_bigendian, m.data)
            frame, err = check_points(pts, m.is_dense, truth, a.tolerance_mm * 1e-3)
            frames.add(frame)
            worst = max(worst, err)
            lost += int((pts["x"] != pts["x"]).sum())
        return (f"{CLOUDS} clouds match truth frames {sorted(frames)[:6]}..., worst "
                f"{worst * 1e3:.5f} mm, {lost} lost points")
    r.check("A: clouds decode and match the ground truth", layout_and_truth)

    def stamps_increase():
        s = [stamp_s(m.header) for m in t["a"]]
        _assert(len(s) >= CLOUDS, f"only {len(s)} clouds")
        _assert(all(y > x for x, y in zip(s, s[1:])), "stamps not increasing")
    r.check("A: stamps increase", stamps_increase)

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
        q = tf[0].qos_profile
        _assert(tf[0].topic_type == "tf2_msgs/msg/TFMessage", tf[0].topic_type)
        _assert(q.durability == DurabilityPolicy.TRANSIENT_LOCAL, f"/tf_static durability {q.durability}")
        _assert(q.reliability == ReliabilityPolicy.RELIABLE, f"/tf_static reliability {q.reliability}")
        return "markers reliable+volatile, /tf_static reliable+transient local"
    r.check("A: writer QoS (markers, /tf_static)", writer_qos)

    r.check("A: /diagnostics", lambda: diagnostics(a, node, t, A))

    for srv in ("recalibrate", "reset_reference"):
        def call(srv=srv):
            c = node.create_client(Trigger, f"{A}/{srv}")
            _assert(c.wait_for_service(timeout_sec=a.timeout), "service not discovered")
            res = wait_future(node, c.call_async(Trigger.Request()), max(a.timeout, 60.0))
            _assert(isinstance(res.success, bool) and res.message, f"answer {res}")
            return f"success={res.success}: {res.message}"
        r.check(f"A: ~/{srv} answers", call)

    def still_publishing():
        n = len(t["a"])
        _assert(spin_until(node, lambda: len(t["a"]) >= n + 5, a.timeout), "clouds stopped")
    r.check("A: clouds continue after the service calls", still_publishing)

    if a.basic:
        return
    sensor = Sensor(a.recording)
    frames = ("interop_tip_left_optical_frame", "interop_tip_right_optical_frame")

    def images():
        spin_until(node, lambda: min(len(t["a_left"]), len(t["a_right"])) >= 8, a.timeout)
        cloud_stamps = {stamp_s(m.header) for m in t["a_all"]}
        seen = []
        for side, key in ((0, "a_left"), (1, "a_right")):
            imgs = t[key]
            _assert(len(imgs) >= 8, f"{len(imgs)} images on {A}/{key[2:]}/image_raw")
            for m in imgs[:8]:
                seen.append(check_mono8(m, sensor, frames[side], side))
                _assert(stamp_s(m.header) in cloud_stamps, "an image stamp is no cloud's stamp")
        rate = rate_hz([stamp_s(m.header) for m in t["a_left"]])
        limited(rate, 10, "image_rate_hz")
        return f"16 images are recording frames {sorted(set(seen))[:8]}..., {rate:.1f} Hz"
    r.check("A: left and right image_raw decode to the recording's pixels at 10 Hz", images)

    def camera_info():
        spin_until(node, lambda: min(len(t["a_left_info"]), len(t["a_right_info"])) >= 2, a.timeout)
        rights = {stamp_s(m.header): m for m in t["a_right_info"]}
        pairs = [(m, rights[stamp_s(m.header)]) for m in t["a_left_info"] if stamp_s(m.header) in rights]
        _assert(pairs, f"no left and right camera_info with one stamp "
                       f"({len(t['a_left_info'])} left, {len(t['a_right_info'])} right)")
        image_stamps = {stamp_s(m.header) for m in t["a_left"]}
        _assert(stamp_s(pairs[0][0].header) in image_stamps or len(image_stamps) < 2,
                "camera_info stamps are not the images'")
        base = check_camera_info(*pairs[-1], sensor, frames)
        return f"K, D, R as configured; baseline from P {base * 1e3:.4f} mm"
    r.check("A: camera_info matches the configuration (K, D, baseline from P)", camera_info)

    def overlay():
        spin_until(node, lambda: len(t["a_overlay"]) >= 3, a.timeout)
        o = t["a_overlay"]
        _assert(len(o) >= 3, f"{len(o)} overlays")
        what = check_overlay(o[-1], frames[0])
        rate = rate_hz([stamp_s(m.header) for m in o])
        limited(rate, 5, "markers_image_rate_hz")
        return f"{what}, {rate:.1f} Hz"
    r.check("A: ~/markers/image is the overlay at 5 Hz", overlay)


def diagnostics(a, node, t, name):
    """The pipeline status of node `name` from the running pipeline."""
    status = f"{name}: pipeline"

    def mine():
        # From the running pipeline: frames published, and some in the last interval (B's
        # recalibration can starve its pipeline for a second on a loaded machine).
        def running(s):
            kv = {kv.key: kv.value for kv in s.values}
            return (int(kv.get("frames published", "0")) > 0
                    and float(kv.get("frame rate (Hz)", "0")) > 0)
        return [s for d in t["diag"] for s in d.status if s.name == status and running(s)]
    if not spin_until(node, lambda: bool(mine()), max(a.timeout, 5.0)):
        names = sorted({s.name for d in t["diag"] for s in d.status})
        raise AssertionError(f"no status named {status!r} from the running pipeline in "
                             f"{len(t['diag'])} arrays (names: {names})")
    s = mine()[-1]
    keys = {kv.key: kv.value for kv in s.values}
    missing = [k for k in DIAG_KEYS if k not in keys]
    _assert(not missing, f"missing keys {missing}")
    _assert(s.level in (b"\x00", b"\x01", b"\x02", 0, 1, 2), f"level {s.level!r}")
    _assert(int(keys["markers total"]) >= int(keys["markers tracked"]) > 0, str(keys))
    _assert(float(keys["frame rate (Hz)"]) > 0, f"frame rate {keys['frame rate (Hz)']}")
    _assert(keys.get("ros clouds dropped") == "0", f"ros clouds dropped {keys.get('ros clouds dropped')}")
    return (f"{status!r}, level {s.level!r}, {keys['frame rate (Hz)']} Hz, p99 "
            f"{keys['latency p99 (ms)']} ms, ros images dropped {keys.get('ros images dropped')}")


def run_b(a, r, node, t, launcher, notify):
    def discovered():
        if not spin_until(node, lambda: ("thumb", "/hand") in node.get_node_names_and_namespaces()
                          or launcher.poll() is not None, a.timeout):
            raise AssertionError(f"nodes seen: {node.get_node_names_and_namespaces()}")
        _assert(launcher.poll() is None, f"launch exited ({launcher.returncode})")
        return B
    r.check("B: started by launch/gelstereo.launch.py, discovered as /hand/thumb", discovered)

    def remapped():
        if not spin_until(node, lambda: len(t["b"]) >= CLOUDS, a.timeout):
            raise AssertionError(f"{len(t['b'])} clouds on {B_POINTS} in {a.timeout} s")
        old = node.get_publishers_info_by_topic(f"{B}/markers")
        _assert(not old, f"{len(old)} publishers still on {B}/markers")
        info = node.get_publishers_info_by_topic(B_POINTS)
        _assert(len(info) == 1 and (info[0].node_name, info[0].node_namespace) == ("thumb", "/hand"),
                f"publishers on {B_POINTS}: {[(i.node_namespace, i.node_name) for i in info]}")
        _assert(info[0].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL,
                f"durability {info[0].qos_profile.durability} (the parameter file says transient_local)")
        m = t["b"][-1]
        decode_cloud(m.fields, m.point_step, m.height, m.width, m.row_step, m.is_bigendian, m.data)
        return f"{len(t['b'])} clouds on {B_POINTS}, none on {B}/markers; writer transient local"
    r.check("B: -r markers:=/hand/thumb/points, the writer as the parameter file says", remapped)

    def ready_after_first_cloud():
        spin_until(node, lambda: notify.ready_at() is not None, a.timeout)
        ready = notify.ready_at()
        _assert(ready is not None, f"no READY=1 in {len(notify.messages)} notifications")
        # The writer keeps its clouds for late subscribers: the first received is the first sent.
        first = stamp_s(t["b"][0].header)
        before = [m for tm, m in notify.messages if tm < ready]
        _assert(ready >= first, f"READY=1 {first - ready:.3f} s before the first cloud was captured")
        _assert(all("fps" not in m for m in before), f"health before READY: {before}")
        _assert(before and any("calibrating" in m or "starting" in m for m in before),
                f"no start-up STATUS before READY: {before}")
        return (f"READY=1 {ready - first:.3f} s after the first cloud's capture, after "
                f"{len(before)} start-up notifications")
    r.check("B: READY=1 only after the first published cloud (fake NOTIFY_SOCKET)", ready_after_first_cloud)

    params = AsyncParameterClient(node, B)

    def values(names):
        res = wait_future(node, params.get_parameters(names), a.timeout)
        return [parameter_value_to_python(v) for v in res.values]

    def precedence():
        _assert(params.wait_for_services(timeout_sec=a.timeout), "parameter services not found")
        got = dict(zip(["image_rate_hz", "markers_image_rate_hz", "gate.min_markers", "durability"],
                       values(["image_rate_hz", "markers_image_rate_hz", "gate.min_markers",
                               "durability"])))
        want = {"image_rate_hz": 5.0, "markers_image_rate_hz": 2.0, "gate.min_markers": 40,
                "durability": "transient_local"}
        _assert(got == want, f"{got} != {want}")
        return "image_rate_hz 5.0 (-p over the file's 7.0), markers_image_rate_hz 2.0, gate.min_markers 40"
    r.check("B: -p above --params-file above the TOML", precedence)

    def image_rates():
        spin_until(node, lambda: len(t["b_left"]) >= 8 and len(t["b_overlay"]) >= 4, a.timeout)
        raw = rate_hz([stamp_s(m.header) for m in t["b_left"]])
        over = rate_hz([stamp_s(m.header) for m in t["b_overlay"]])
        _assert(len(t["b_left"]) >= 8 and len(t["b_overlay"]) >= 4,
                f"{len(t['b_left'])} images, {len(t['b_overlay'])} overlays")
        limited(raw, 5, "image_raw: -p image_rate_hz:=5 over the file's 7")
        limited(over, 2, "markers/image: the file's markers_image_rate_hz 2")
        return f"image_raw {raw:.2f} Hz, markers/image {over:.2f} Hz"
    r.check("B: the image rates are the parameters'", image_rates)

    def listed():
        res = wait_future(node, params.list_parameters(), a.timeout)
        names = set(res.result.names)
        want = {"use_sim_time", "image_rate_hz", "markers_image_rate_hz", "publish_image_raw",
                "frame_id", "depth", "gate.min_markers", "contact.threshold_mm", "source.path"}
        _assert(want <= names, f"missing {sorted(want - names)} of {sorted(names)}")
        _assert("gate" in res.result.prefixes, f"prefixes {res.result.prefixes}")
        d = wait_future(node, params.describe_parameters(["depth", "image_rate_hz"]), a.timeout)
        depth, rate = d.descriptors
        _assert(depth.read_only and depth.description, f"depth {depth}")
        _assert(not rate.read_only and rate.floating_point_range, f"image_rate_hz {rate}")
        return f"{len(names)} parameters; depth read-only, image_rate_hz settable with a range"
    r.check("B: parameters listed and described", listed)

    def set_at_run_time():
        res = wait_future(node, params.set_parameters(
            [Parameter("frame_id", Parameter.Type.STRING, "thumb_tactile_frame")]), a.timeout)
        _assert(res.results[0].successful, f"refused: {res.results[0].reason}")
        _assert(values(["frame_id"]) == ["thumb_tactile_frame"], "frame_id reads back otherwise")
        n = len(t["b"])
        _assert(spin_until(node, lambda: any(m.header.frame_id == "thumb_tactile_frame"
                                             for m in t["b"][n:]), a.timeout),
                "the clouds kept their frame id")
        ev = [e for e in t["events"] if e.node == B
              and any(p.name == "frame_id" for p in e.changed_parameters)]
        _assert(ev, f"no /parameter_events for {B} frame_id in {len(t['events'])} events")
        bad = wait_future(node, params.set_parameters([
            Parameter("depth", Parameter.Type.INTEGER, 3),
            Parameter("no_such_parameter", Parameter.Type.INTEGER, 1),
            Parameter("image_rate_hz", Parameter.Type.STRING, "fast"),
        ]), a.timeout).results
        _assert([x.successful for x in bad] == [False] * 3, f"{bad}")
        _assert("read-only" in bad[0].reason and "not declared" in bad[1].reason, f"{bad}")
        return f"frame_id set, on the clouds and /parameter_events; refused: {bad[0].reason!r}"
    r.check("B: a settable parameter set at run time; read-only, unknown, mistyped refused", set_at_run_time)

    def sim_time():
        # use_sim_time set at run time: the clouds are then stamped on /clock's time.
        clock = node.create_publisher(Clock, "/clock", 10)
        tick = [0]

        def publish():
            m = Clock()
            m.clock.sec, m.clock.nanosec = 1000 + tick[0] // 10, (tick[0] % 10) * 100_000_000
            clock.publish(m)
            tick[0] += 1
        timer = node.create_timer(0.1, publish)
        try:
            res = wait_future(node, params.set_parameters(
                [Parameter("use_sim_time", Parameter.Type.BOOL, True)]), a.timeout)
            _assert(res.results[0].successful, f"refused: {res.results[0].reason}")
            n = len(t["b"])
            on_clock = lambda: any(999 <= m.header.stamp.sec <= 1000 + tick[0] // 10 + 1
                                   for m in t["b"][n:])
            _assert(spin_until(node, on_clock, a.timeout),
                    f"stamps {[m.header.stamp.sec for m in t['b'][n:]][-3:]} with /clock at "
                    f"{1000 + tick[0] // 10} s")
            got = [m.header.stamp.sec for m in t["b"][n:] if m.header.stamp.sec < 10**6][-1]
        finally:
            wait_future(node, params.set_parameters(
                [Parameter("use_sim_time", Parameter.Type.BOOL, False)]), a.timeout)
            node.destroy_timer(timer)
            node.destroy_publisher(clock)
        return f"a cloud stamped {got} s with /clock at {1000 + tick[0] // 10} s"
    r.check("B: use_sim_time set at run time stamps the clouds on /clock", sim_time)

    def recalibrate_twice():
        c = node.create_client(Trigger, f"{B}/recalibrate")
        _assert(c.wait_for_service(timeout_sec=a.timeout), "service not discovered")
        t0 = time.monotonic()
        futs = [c.call_async(Trigger.Request()), None]
        spin_until(node, lambda: False, 0.05)
        futs[1] = c.call_async(Trigger.Request())
        answered = [None, None]

        def done():
            for i, f in enumerate(futs):
                if f.done() and answered[i] is None:
                    answered[i] = time.monotonic() - t0
            return all(f.done() for f in futs)
        _assert(spin_until(node, done, 35.0), "not both answered within service_timeout_s (30 s)")
        first, second = (f.result() for f in futs)
        # The first runs: it may pass or fail the quality gate (replayed rest frames on a loaded
        # machine), but it is not refused.
        _assert("already running" not in first.message and "contact" not in first.message,
                f"the first was refused: {first.message}")
        _assert(not second.success and "already running" in second.message,
                f"the second: success={second.success}: {second.message}")
        _assert(answered[1] < answered[0], f"the refusal came after the result ({answered})")
        return (f"first in {answered[0]:.2f} s: {first.message}; second refused in "
                f"{answered[1]:.2f} s: {second.message}")
    r.check("B: a second ~/recalibrate is refused while one runs", recalibrate_twice)

    def rosout():
        def warned():
            return [m for m in t["rosout"] if m.name == "hand.thumb" and m.level == 30
                    and "skipped" in m.msg and f"frame {TRUNCATED}" in m.msg]
        spin_until(node, lambda: bool(warned()), a.timeout)
        w = warned()
        _assert(w, f"no warning of hand.thumb on /rosout in {len(t['rosout'])} records "
                   f"({sorted({(m.name, m.level) for m in t['rosout']})})")
        infos = {m.name for m in t["rosout"] if m.level == 20}
        _assert({"hand.thumb", "interop.tip"} <= infos, f"start-up info from {sorted(infos)}")
        return f"{w[0].name} [WARN] {w[0].msg}"
    r.check("B: the truncated frame's warning on /rosout, named hand.thumb", rosout)


def run_both(a, r, node, t):
    def distinct():
        da = diagnostics(a, node, t, A)
        db = diagnostics(a, node, t, B)
        fa = {m.header.frame_id for m in t["a"]}
        fb = {m.header.frame_id for m in t["b"][:5]}
        _assert(fa == {"interop_tip_left_optical_frame"} and fb == {"hand_thumb_left_optical_frame"},
                f"frames {fa} and {fb}")
        tf = {(i.node_namespace, i.node_name) for i in node.get_publishers_info_by_topic("/tf_static")}
        _assert({(NS, NODE), ("/hand", "thumb")} <= tf, f"/tf_static publishers {tf}")
        return f"{da.split(',')[0]} and {db.split(',')[0]}; frames {fa.pop()} and {fb.pop()}"
    r.check("A and B: distinct diagnostics names and frame ids", distinct)


if __name__ == "__main__":
    main()
