"""Shared by the interop checks: the recording's ground truth and the ~/markers layout.

A cloud is checked against the truth independently of how it was produced: it is matched to
the truth frame it is closest to (the publisher loops, and a daemon reconstructs with some
error), and every tracked marker must lie within a tolerance of the truth there.
"""
import json
import math
from pathlib import Path

import numpy as np

# sensor_msgs/PointField datatypes
FLOAT32, UINT32 = 7, 6
FIELDS = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32),
          ("dx", 12, FLOAT32), ("dy", 16, FLOAT32), ("dz", 20, FLOAT32), ("id", 24, UINT32)]
POINT = np.dtype({"names": [f[0] for f in FIELDS],
                  "formats": ["<f4"] * 6 + ["<u4"],
                  "offsets": [f[1] for f in FIELDS], "itemsize": 28})
DIAG_KEYS = ["frame rate (Hz)", "latency p50 (ms)", "latency p99 (ms)", "frames dropped",
             "frames skipped", "markers tracked", "markers total", "calibration method",
             "calibration source", "calibration residual (mm)",
             "calibration predicted error (mm)", "calibration age (s)",
             "recalibrating", "log writes dropped"]


class Truth:
    """Per frame: ids and positions in metres of the markers both cameras see."""

    def __init__(self, recording):
        tdir = Path(recording) / "truth"
        files = sorted(tdir.glob("*.json"))
        if not files:
            raise SystemExit(f"{tdir}: no truth files")
        self.frames = []
        self.all_ids = set()
        for f in files:
            t = json.loads(f.read_text())
            self.all_ids |= {m["id"] for m in t["markers"]}
            seen = {m["id"]: np.array(m["position"], dtype=float) * 1e-3
                    for m in t["markers"] if m["left"] is not None and m["right"] is not None}
            self.frames.append(seen)
        self.rest = self.frames[0]
        self.ids = sorted(set().union(*[set(f) for f in self.frames]))

    def match(self, ids, xyz):
        """(frame index, max error in m) of the frame closest to the tracked points."""
        best = (None, math.inf)
        for i, f in enumerate(self.frames):
            common = [k for k, m in enumerate(ids) if m in f]
            if len(common) < max(3, len(ids) // 2):
                continue
            want = np.array([f[ids[k]] for k in common])
            err = float(np.max(np.linalg.norm(xyz[common] - want, axis=1)))
            if err < best[1]:
                best = (i, err)
        return best


def decode_cloud(fields, point_step, height, width, row_step, is_bigendian, data):
    """The points of a ~/markers cloud as a structured array, after checking the layout."""
    got = [(f.name, f.offset, f.datatype, f.count) for f in fields]
    want = [(n, o, d, 1) for n, o, d in FIELDS]
    assert got == want, f"fields {got} != {want}"
    assert (height, point_step, row_step, is_bigendian) == (1, 28, 28 * width, False), \
        f"layout height={height} point_step={point_step} row_step={row_step} big={is_bigendian}"
    assert len(data) == 28 * width, f"data has {len(data)} bytes for {width} points"
    return np.frombuffer(bytes(data), dtype=POINT)


def check_points(pts, is_dense, truth, tol_m):
    """Checks ids, NaNs against is_dense and positions and displacements against the truth.
    Returns (frame index, max position error in m)."""
    ids = pts["id"].astype(int).tolist()
    assert ids == sorted(set(ids)), "ids not unique and in order"
    assert set(ids) <= truth.all_ids, f"ids {sorted(set(ids) - truth.all_ids)[:5]} not in the layout"
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(float)
    d = np.stack([pts["dx"], pts["dy"], pts["dz"]], axis=1).astype(float)
    lost = np.isnan(xyz).any(axis=1)
    assert bool(is_dense) == (not lost.any()), f"is_dense={is_dense} with {int(lost.sum())} lost"
    assert np.isnan(d[lost]).all(), "a lost marker has a displacement"
    tracked = [k for k in range(len(ids)) if not lost[k]]
    assert tracked, "no tracked markers"
    tids = [ids[k] for k in tracked]
    frame, err = truth.match(tids, xyz[tracked])
    assert frame is not None and err <= tol_m, \
        f"no truth frame within {tol_m * 1e3:.3f} mm (best: frame {frame}, {err * 1e3:.4f} mm)"
    for k in tracked:
        if ids[k] in truth.rest and not np.isnan(d[k]).any():
            want = truth.frames[frame][ids[k]] - truth.rest[ids[k]]
            assert np.linalg.norm(d[k] - want) <= 2 * tol_m + 1e-6, \
                f"marker {ids[k]}: displacement {d[k]} != {want} (from frame 0)"
    return frame, err


class Report:
    """Collects named checks and prints the closing 'N passed, N failed' line."""

    def __init__(self):
        self.passed, self.failed = 0, 0

    def check(self, name, fn):
        try:
            detail = fn()
            self.passed += 1
            print(f"PASS {name}" + (f": {detail}" if detail else ""), flush=True)
        except Exception as e:  # noqa: BLE001 (a failed check is reported, not raised)
            self.failed += 1
            print(f"FAIL {name}: {type(e).__name__}: {e}", flush=True)

    def finish(self, label):
        print(f"{label}: {self.passed} passed, {self.failed} failed", flush=True)
        return 0 if self.failed == 0 and self.passed > 0 else 1


def in_loopback_namespace():
    """True when the only network interface is loopback (the DDS rule of this project)."""
    # /proc/net/dev follows the process's network namespace (sysfs need not).
    try:
        with open("/proc/net/dev") as f:
            names = [line.split(":")[0].strip() for line in f.readlines()[2:]]
    except OSError:
        return False
    return names == ["lo"]


class Sensor:
    """The cameras of a recording's sensor configuration (its manifest's TOML), in ROS units."""

    def __init__(self, recording):
        import tomllib
        manifest = json.loads((Path(recording) / "manifest.json").read_text())
        cams = tomllib.loads(manifest["sensor_config"])["cameras"]
        self.cameras = [cams["left"], cams["right"]]
        # The stereo extrinsics' translation is in mm: the baseline in metres.
        self.translation = np.array(cams["extrinsics"]["translation"], dtype=float)
        self.baseline_m = float(np.linalg.norm(self.translation)) * 1e-3
        self.recording = Path(recording)
        self._frames = None

    def frames(self):
        """The recording's images as bytes: [(left, right)] per frame (PNG decoded once)."""
        if self._frames is None:
            from PIL import Image as Pil
            d = self.recording / "frames"
            n = len(list(d.glob("*_left.png")))
            self._frames = [tuple(Pil.open(d / f"{i:06d}_{s}.png").convert("L").tobytes()
                                  for s in ("left", "right")) for i in range(n)]
        return self._frames


def check_camera_info(left, right, sensor, frames):
    """camera_info of both cameras against the configuration: size, K, plumb_bob D, R a
    rotation, P of the rectified pair with Tx = -f B on the right (B the baseline in m), as
    stereo_image_proc reads it. `frames` are the expected (left, right) frame ids."""
    for info, cam, frame in zip((left, right), sensor.cameras, frames):
        assert info.header.frame_id == frame, f"frame_id {info.header.frame_id!r} != {frame!r}"
        assert (info.width, info.height) == (cam["width"], cam["height"]), \
            f"size {info.width}x{info.height}"
        k = np.array(info.k, dtype=float).reshape(3, 3)
        want = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
        assert np.allclose(k, want, atol=1e-9), f"K {k.tolist()} != {want.tolist()}"
        assert info.distortion_model == "plumb_bob", info.distortion_model
        assert np.allclose(list(info.d), cam["distortion"], atol=1e-12), f"D {list(info.d)}"
        r = np.array(info.r, dtype=float).reshape(3, 3)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0, "R"
    pl = np.array(left.p, dtype=float).reshape(3, 4)
    pr = np.array(right.p, dtype=float).reshape(3, 4)
    assert np.allclose(pl[:, :3], pr[:, :3]) and pl[0, 3] == 0 and pr[1, 3] == 0, "P"
    base = -pr[0, 3] / pr[0, 0]
    assert abs(base - sensor.baseline_m) < 1e-9, \
        f"baseline from P {base * 1e3:.6f} mm != {sensor.baseline_m * 1e3:.6f} mm"
    # Rectified, the baseline (the right camera's centre in the left frame) is the x axis.
    along = np.array(left.r, dtype=float).reshape(3, 3) @ (sensor.translation
                                                         / np.linalg.norm(sensor.translation))
    assert np.allclose(along, [1, 0, 0], atol=1e-9), f"left R turns the baseline to {along}"
    return base


def check_mono8(msg, sensor, frame_id, side):
    """An image_raw: mono8 of the camera's size in its optical frame, whose pixels are exactly
    one of the recording's frames (replayed images are not altered). Returns the frame index."""
    cam = sensor.cameras[side]
    assert msg.encoding == "mono8", msg.encoding
    assert (msg.width, msg.height, msg.step) == (cam["width"], cam["height"], cam["width"]), \
        f"{msg.width}x{msg.height} step {msg.step}"
    assert not msg.is_bigendian and msg.header.frame_id == frame_id, \
        f"frame_id {msg.header.frame_id!r}"
    data = bytes(msg.data)
    assert len(data) == msg.step * msg.height, f"{len(data)} bytes"
    hits = [i for i, f in enumerate(sensor.frames()) if f[side] == data]
    assert hits, "the pixels are none of the recording's frames"
    return hits[0]


def check_overlay(msg, frame_id):
    """~/markers/image: rgb8 in the left optical frame, with coloured drawing on the grey
    camera images (the marker ellipses, ids and match lines)."""
    assert msg.encoding == "rgb8" and msg.step == 3 * msg.width, f"{msg.encoding} step {msg.step}"
    assert msg.header.frame_id == frame_id, msg.header.frame_id
    px = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.width, 3)
    coloured = float(np.mean((px.max(axis=2).astype(int) - px.min(axis=2)) > 40))
    assert 0.001 < coloured < 0.5, f"{coloured:.4f} of the pixels coloured"
    return f"{msg.width}x{msg.height}, {coloured * 100:.1f}% drawn in colour"


def rate_hz(stamps):
    """Messages per second from their header stamps (s)."""
    s = sorted(stamps)
    return (len(s) - 1) / (s[-1] - s[0]) if len(s) > 1 and s[-1] > s[0] else 0.0


def stamp_s(header):
    return header.stamp.sec + header.stamp.nanosec * 1e-9
