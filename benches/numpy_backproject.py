#!/usr/bin/env python3
"""Independent NumPy implementation of the refractive stereo back-projection (MODEL.md, GU-RSRT).

Written from the formulas, not from the Rust source, for two purposes:

* a physics check: for each design in the JSON written by the Rust benchmark
  (``cargo bench --bench reconstruct -- --json /tmp/rust_bench.json``), reconstruct the same raw
  pixel pairs and compare with Rust's points; any design off by 1e-6 mm or more fails (exit 1);
* a speed comparison: time the vectorised reconstruction of a batch of about 200,000 pairs (the
  4096 pairs tiled, as the Rust benchmark does) and set it beside Rust's figures.

Usage::

    python3 benches/numpy_backproject.py /tmp/rust_bench.json [--repeat N] [--size N] [--markdown]
        [--chunk N] [--config-dir DIR]

Only what the shipped configurations (config/{tip,palm2,palm1,biotip}.toml) use is supported:
inline cameras with Brown-Conrady (k1, k2, p1, p2, k3) distortion, extrinsics as
``rotation_rpy_deg`` + ``translation`` (right to left: X_left = R X_right + T), the ``plane`` and
``origin`` frames of {S}, and ``plane``, ``sphere`` and ``ellipsoid`` surfaces (optionally
hemispheres). Anything else raises an error rather than being silently ignored.

Conventions (MODEL.md): left camera frame, mm; pixel (0, 0) is the centre of the top-left pixel;
normalised coordinates x = (u - cx) / fx, y = (v - cy) / fy.

NumPy comes from PyPI (see benches/requirements.txt), e.g.
``python3 -m venv /work/venv-numpy && /work/venv-numpy/bin/pip install -r benches/requirements.txt``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Agreement required between this implementation and Rust's reconstruction (mm).
TOLERANCE_MM = 1e-6
# A new intersection must lie this far (mm) ahead of the ray's origin, so that a ray leaving a
# surface does not meet that same surface again at its own origin through rounding.
T_AHEAD = 1e-7
# Undistortion: Newton's method stops when every step is below this (normalised units); a point
# whose re-distorted residual is then above RESIDUAL_MAX is declared failed.
NEWTON_STEP_TOL = 1e-15
NEWTON_MAX_ITERS = 50
RESIDUAL_MAX = 1e-12

Vec = np.ndarray  # (3, N) arrays: one row per coordinate, so every operation is elementwise.


# --------------------------------------------------------------------------------------------
# Small vector helpers on (3, N) arrays (explicit, so no BLAS threading sneaks into the timing).


def dot(a: Vec, b: Vec) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Vec, b: Vec) -> Vec:
    return np.stack(
        (
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        )
    )


def rotate(m: np.ndarray, v: Vec) -> Vec:
    """m (3x3) times each column of v."""
    return np.stack([m[i, 0] * v[0] + m[i, 1] * v[1] + m[i, 2] * v[2] for i in range(3)])


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------------
# The model, from the sensor TOML.


@dataclass
class Camera:
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def distort(self, x: np.ndarray, y: np.ndarray):
        """Brown-Conrady: undistorted -> distorted normalised coordinates, with the Jacobian."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2)  # d radial / d r2
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        # d xd/dx = radial + x * dradial * 2x + 2 p1 y + p2 (2x + 4x), and so on.
        j_xx = radial + 2.0 * x * x * dradial + 2.0 * self.p1 * y + 6.0 * self.p2 * x
        j_yy = radial + 2.0 * y * y * dradial + 6.0 * self.p1 * y + 2.0 * self.p2 * x
        j_xy = 2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y  # = d yd/dx too
        return xd, yd, j_xx, j_xy, j_yy

    def rays(self, u: np.ndarray, v: np.ndarray):
        """Unit ray directions (3, N) in the camera frame for raw pixels, and a validity mask.

        Undistortion by Newton's method on all points at once, started at the distorted point and
        iterated until every step is below NEWTON_STEP_TOL (quadratic convergence: a handful of
        iterations); then each point's residual is checked.
        """
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(NEWTON_MAX_ITERS):
            fx_, fy_, a, b, d = self.distort(x, y)
            ex, ey = fx_ - xd, fy_ - yd
            det = a * d - b * b
            sx = (d * ex - b * ey) / det
            sy = (a * ey - b * ex) / det
            x -= sx
            y -= sy
            step = np.nanmax(np.maximum(np.abs(sx), np.abs(sy)), initial=0.0)
            if not step >= NEWTON_STEP_TOL:  # also stops on all-NaN
                break
        fx_, fy_, *_ = self.distort(x, y)
        ok = np.maximum(np.abs(fx_ - xd), np.abs(fy_ - yd)) < RESIDUAL_MAX
        c = np.stack((x, y, np.ones_like(x)))
        return c / np.sqrt(dot(c, c)), ok


@dataclass
class Shape:
    """One refracting surface in {S}: kind 'plane' (z = offset), or 'ellipsoid' with semi-axes
    (a sphere is an ellipsoid with equal semi-axes, but keeps its own exact normal), optionally the
    hemisphere z_S >= centre z."""

    kind: str
    mu: float  # index of the medium behind the surface
    offset: float = 0.0
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    semi_axes: np.ndarray = field(default_factory=lambda: np.ones(3))
    hemisphere: bool = False
    name: str = ""


@dataclass
class Model:
    left: Camera
    right: Camera
    rot: np.ndarray  # right -> left
    trans: np.ndarray
    s_rot: np.ndarray  # columns: axes of {S} in the left frame
    s_origin: np.ndarray
    shapes: list[Shape]


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), radians."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def s_frame(frame: str, values: dict) -> tuple[np.ndarray, np.ndarray]:
    """Axes (as matrix columns) and origin of {S} in the left camera frame (MODEL.md, Table 2)."""
    if frame == "plane":
        # Normal n = (z_x, z_y, sqrt(1 - z_x^2 - z_y^2)); {S}'s XOY plane is at distance d_xy from
        # the camera centre, its origin the foot of the perpendicular; x axis: e_x made normal to n.
        zx, zy = values["z_x"], values["z_y"]
        n = np.array([zx, zy, math.sqrt(1.0 - zx * zx - zy * zy)])
        ex = unit(np.array([1.0, 0.0, 0.0]) - n[0] * n)
        ey = np.cross(n, ex)
        return np.column_stack((ex, ey, n)), values["d_xy"] * n
    if frame == "origin":
        # Origin (d_x, d_y, d_z); x axis (sqrt(1 - x_y^2 - x_z^2), x_y, x_z); z axis: e_z made
        # normal to x; y completes the right-handed frame.
        xy, xz = values.get("x_y", 0.0), values.get("x_z", 0.0)
        ex = np.array([math.sqrt(1.0 - xy * xy - xz * xz), xy, xz])
        ez = unit(np.array([0.0, 0.0, 1.0]) - ex[2] * ex)
        ey = np.cross(ez, ex)
        origin = np.array([values["d_x"], values["d_y"], values["d_z"]])
        return np.column_stack((ex, ey, ez)), origin
    raise NotImplementedError(f"frame {frame!r}")


def load_model(path: Path) -> Model:
    cfg = tomllib.loads(path.read_text())
    cams = cfg["cameras"]
    if "import" in cams:
        raise NotImplementedError("camera imports: only inline cameras are supported")

    def camera(c: dict) -> Camera:
        d = list(c.get("distortion", [])) + [0.0] * 5
        return Camera(c["fx"], c["fy"], c["cx"], c["cy"], *d[:5])

    ext = cams["extrinsics"]
    if set(ext) != {"rotation_rpy_deg", "translation"}:
        raise NotImplementedError(f"extrinsics keys {sorted(ext)}")
    rot = rpy_matrix(*(math.radians(a) for a in ext["rotation_rpy_deg"]))
    trans = np.array(ext["translation"], dtype=float)

    ref = cfg["refraction"]
    values = {k: float(v) for k, v in ref["values"].items()}

    def num(x):
        return values[x] if isinstance(x, str) else float(x)

    s_rot, s_origin = s_frame(ref["frame"], values)
    shapes = []
    for s in ref["surfaces"]:
        sh = dict(s["shape"])
        kind = sh.pop("type")
        mu = num(s["medium"])
        name = s.get("name", "")
        if kind == "plane":
            if sh.pop("aperture", None) is not None:
                raise NotImplementedError("plane aperture")
            shapes.append(Shape("plane", mu, offset=num(sh.pop("offset")), name=name))
        elif kind in ("sphere", "ellipsoid"):
            if kind == "sphere":
                r = num(sh.pop("radius"))
                axes = np.array([r, r, r])
            else:
                axes = np.array([num(a) for a in sh.pop("semi_axes")])
            center = np.array(sh.pop("center", [0.0, 0.0, 0.0]), dtype=float)
            hemi = bool(sh.pop("hemisphere", False))
            if sh.pop("clips", []):
                raise NotImplementedError("explicit clips")
            shapes.append(
                Shape(kind, mu, center=center, semi_axes=axes, hemisphere=hemi, name=name)
            )
        else:
            raise NotImplementedError(f"surface type {kind!r}")
        if sh:
            raise NotImplementedError(f"shape keys {sorted(sh)}")
    return Model(camera(cams["left"]), camera(cams["right"]), rot, trans, s_rot, s_origin, shapes)


# --------------------------------------------------------------------------------------------
# Ray tracing, in {S} (every surface of a design is given in the one frame {S}).


def intersect(shape: Shape, o: Vec, d: Vec):
    """First point ahead of o (unit d) on the surface, with the unit normal oriented along d.

    Returns (point, normal, ok). Points with no valid intersection have ok False (and NaNs).
    """
    if shape.kind == "plane":
        t = (shape.offset - o[2]) / d[2]  # d_z = 0 gives inf/NaN, rejected below
        ok = np.isfinite(t) & (t > T_AHEAD)
        p = o + t * d
        n = np.zeros_like(d)
        n[2] = np.sign(d[2])
        return p, n, ok

    # Ellipsoid sum(((p - c) / s)^2) = 1. In scaled coordinates q = (p - c) / s it is the unit
    # sphere: |q0 + t e|^2 = 1 with q0 = (o - c) / s, e = d / s, i.e. A t^2 + 2 B t + C = 0.
    s = shape.semi_axes[:, None]
    c = shape.center[:, None]
    q0 = (o - c) / s
    e = d / s
    A = dot(e, e)
    B = dot(q0, e)
    C = dot(q0, q0) - 1.0
    disc = B * B - A * C
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    # Cancellation-free pair of roots: q = -(B + sign(B) sqrt(disc)), t = q / A and C / q.
    qq = -(B + np.copysign(root, B))
    ta, tb = qq / A, C / qq
    t_near, t_far = np.minimum(ta, tb), np.maximum(ta, tb)

    def keep(t):
        p = o + t * d
        good = t > T_AHEAD  # False for NaN
        if shape.hemisphere:
            good &= p[2] >= shape.center[2]
        return good

    near_ok = keep(t_near)
    t = np.where(near_ok, t_near, t_far)
    ok = near_ok | keep(t_far)
    p = o + t * d
    if shape.kind == "sphere":
        n = (p - c) / s  # radius: already unit
    else:
        g = (p - c) / (s * s)  # gradient / 2
        n = g / np.sqrt(dot(g, g))
    n = n * np.where(dot(n, d) < 0.0, -1.0, 1.0)
    return p, n, ok


def refract(d: Vec, n: Vec, ratio: float):
    """Vector Snell's law: r' = a r + (sqrt(1 - a^2 (1 - c^2)) - a c) n, a = mu_in / mu_out,
    c = r . n with n along the travel; ok False on total internal reflection."""
    c = dot(d, n)
    k = 1.0 - ratio * ratio * (1.0 - c * c)
    ok = k >= 0.0
    return ratio * d + (np.sqrt(np.where(ok, k, np.nan)) - ratio * c) * n, ok


def trace(model: Model, o: Vec, d: Vec):
    """Traces rays (given in {S}) through the surfaces in order; returns the rays in the last
    medium and a validity mask."""
    ok = np.ones(d.shape[1], dtype=bool)
    mu = 1.0
    for shape in model.shapes:
        o, n, hit = intersect(shape, o, d)
        d, through = refract(d, n, mu / shape.mu)
        ok &= hit & through
        mu = shape.mu
    return o, d, ok


def closest_approach(oa: Vec, da: Vec, ob: Vec, db: Vec):
    """Midpoint of the common perpendicular of two lines, and its length.

    With m = da x db: ta = ((ob - oa) x db) . m / |m|^2, tb = ((ob - oa) x da) . m / |m|^2.
    """
    m = cross(da, db)
    m2 = dot(m, m)
    w = ob - oa
    ta = dot(cross(w, db), m) / m2
    tb = dot(cross(w, da), m) / m2
    pa = oa + ta * da
    pb = ob + tb * db
    gap = pa - pb
    ok = (ta > 0.0) & (tb > 0.0) & (m2 > 1e-14)
    return 0.5 * (pa + pb), np.sqrt(dot(gap, gap)), ok


def reconstruct(model: Model, pairs: np.ndarray) -> np.ndarray:
    """(N, 4) raw pixel pairs [ul, vl, ur, vr] -> (N, 4) [x, y, z, gap] in the left camera frame
    (mm); NaN rows where either ray fails."""
    dl, okl = model.left.rays(pairs[:, 0], pairs[:, 1])
    dr, okr = model.right.rays(pairs[:, 2], pairs[:, 3])
    n = pairs.shape[0]
    # Both rays into {S}: p_S = S^T (p_L - s_origin); the right ray first to the left frame.
    st = model.s_rot.T
    ol = np.broadcast_to((st @ (-model.s_origin))[:, None], (3, n))
    orr = np.broadcast_to((st @ (model.trans - model.s_origin))[:, None], (3, n))
    dl_s = rotate(st, dl)
    dr_s = rotate(st @ model.rot, dr)
    ol, dl_s, okl2 = trace(model, ol, dl_s)
    orr, dr_s, okr2 = trace(model, orr, dr_s)
    p_s, gap, okc = closest_approach(ol, dl_s, orr, dr_s)
    p = rotate(model.s_rot, p_s) + model.s_origin[:, None]
    out = np.column_stack((p.T, gap))
    out[~(okl & okr & okl2 & okr2 & okc)] = np.nan
    return out


# --------------------------------------------------------------------------------------------
# The benchmark.


def time_ns_per_pair(model: Model, batch: np.ndarray, repeat: int, chunk: int = 0) -> float:
    """Median over `repeat` runs of the time to reconstruct `batch`, per pair (ns); with `chunk`,
    the batch goes through in slices of that many pairs (cache-sized temporaries)."""
    step = chunk if chunk > 0 else batch.shape[0]

    def run():
        for i in range(0, batch.shape[0], step):
            reconstruct(model, batch[i : i + step])

    run()  # warm up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / batch.shape[0] * 1e9


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", type=Path, help="output of the Rust benchmark's --json")
    ap.add_argument("--repeat", type=int, default=7, help="timed repetitions (median), default 7")
    ap.add_argument("--size", type=int, default=200_000, help="pairs per timed batch")
    ap.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    ap.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="reconstruct the timed batch in slices of this many pairs (default: one call)",
    )
    ap.add_argument(
        "--config-dir",
        type=Path,
        default=Path(__file__).resolve().parent.parent / "config",
        help="where {design}.toml are (default: the crate's config/)",
    )
    args = ap.parse_args()

    designs = json.loads(args.json.read_text())
    rows = []
    failed = False
    for entry in designs:
        name = entry["design"]
        model = load_model(args.config_dir / f"{name}.toml")
        pairs = np.array(entry["pairs"], dtype=float)
        rust = np.array(entry["points"], dtype=float)
        ours = reconstruct(model, pairs)
        bad = int(np.isnan(ours).any(axis=1).sum())
        diff = np.abs(ours - rust)
        d_xyz = float(np.max(diff[:, :3])) if bad == 0 else math.inf
        d_gap = float(np.max(diff[:, 3])) if bad == 0 else math.inf
        d_max = max(d_xyz, d_gap)
        ok = d_max < TOLERANCE_MM
        failed |= not ok
        print(
            f"{name:<7} {pairs.shape[0]} pairs: max |dx,dy,dz| = {d_xyz:.3e} mm, "
            f"max |dgap| = {d_gap:.3e} mm, failed rays {bad}, "
            f"gap median {np.median(rust[:, 3]):.2e} mm -> {'ok' if ok else 'DISAGREES'}",
            flush=True,
        )
        idx = np.arange(args.size) % pairs.shape[0]
        batch = np.ascontiguousarray(pairs[idx])
        ns = time_ns_per_pair(model, batch, args.repeat, args.chunk)
        one, allc = entry["ns_per_pair_one_thread"], entry["ns_per_pair_all_cores"]
        rows.append((name, one, allc, entry.get("threads"), ns, ns / one, d_max))

    threads = rows[0][3] if rows else "?"
    head = (
        "design",
        "Rust ns/pair (1 thread)",
        f"Rust ns/pair ({threads} threads)",
        "NumPy ns/pair",
        "NumPy / Rust 1-thread",
        "max |diff| mm",
    )
    cells = [
        (n, f"{o:.1f}", f"{a:.1f}", f"{ns:.1f}", f"{r:.1f}x", f"{d:.1e}")
        for n, o, a, _, ns, r, d in rows
    ]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head)]
    print()
    how = f" in slices of {args.chunk}" if args.chunk > 0 else " in one call"
    print(f"NumPy {np.__version__}, batch {args.size} pairs{how}, median of {args.repeat} runs")
    print("  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(head, widths))))
    for c in cells:
        print("  ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(c, widths))))
    if args.markdown:
        print()
        print("| " + " | ".join(h.replace("|", "\\|") for h in head) + " |")
        print("|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|")
        for c in cells:
            print("| " + " | ".join(c) + " |")
    if failed:
        print(f"\nFAIL: NumPy and Rust disagree by {TOLERANCE_MM:g} mm or more", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
