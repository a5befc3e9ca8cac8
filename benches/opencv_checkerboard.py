#!/usr/bin/env python3
"""OpenCV next to gelstereo on the same checkerboard views: corner accuracy, calibration accuracy
and time.

    cargo bench --bench checkerboard -- --out DIR      # renders DIR/*.png, truth.json, ours.json
    /work/venv-cv/bin/python benches/opencv_checkerboard.py DIR [--json OUT]

Needs numpy and opencv-python-headless (a virtualenv: python3 -m venv /work/venv-cv &&
/work/venv-cv/bin/pip install opencv-python-headless numpy). Runs on the PNGs and exact corner
projections the Rust bench wrote (truth.json) and reads our figures from ours.json, so both sides
see the very same pixels:

- findChessboardCornersSB (flags 0, and CALIB_CB_ACCURACY);
- findChessboardCorners (adaptive threshold + normalise) + cornerSubPix (11 x 11 window,
  100 iterations or 1e-4 px), the classic pipeline;
- calibrateCamera per camera, then stereoCalibrate (CALIB_USE_INTRINSIC_GUESS, joint refinement
  of everything), on each detector's corners and on ours.

OpenCV's corner order may differ from the truth's by a reversal or a flip; each view's corners are
matched to the truth in the order that fits best (this favours OpenCV, never us). Pixel (0, 0) is
the centre of the top-left pixel on both sides. Times are medians of repetitions, one thread.
"""
import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

cv2.setNumThreads(1)


def median_time(fn, reps):
    ts, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def best_order(c, truth, cols, rows):
    """The ordering of OpenCV's corners closest to the truth, and the per-corner errors."""
    g = c.reshape(rows, cols, 2)
    cands = [g, g[::-1, ::-1], g[::-1, :], g[:, ::-1]]
    best = None
    for k in cands:
        e = np.linalg.norm(k.reshape(-1, 2) - truth, axis=1)
        if best is None or e.mean() < best.mean():
            best = e
            out = k.reshape(-1, 2)
    return out, best


def detect_sb(flags):
    def f(img, size):
        ok, c = cv2.findChessboardCornersSB(img, size, flags=flags)
        return c if ok else None

    return f


def detect_classic(img, size):
    ok, c = cv2.findChessboardCorners(
        img, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    return cv2.cornerSubPix(img, c, (5, 5), (-1, -1), crit)


def rig_from_cv(K1, D1, K2, D2, R, T):
    Rl = R.T
    Tl = -R.T @ T.reshape(3)
    return K1, D1.reshape(-1), K2, D2.reshape(-1), Rl, Tl


def calib_errors(K1, K2, R, T, truth):
    def cam(K, t):
        return {
            "f_rel": max(abs(K[0, 0] - t["fx"]) / t["fx"], abs(K[1, 1] - t["fy"]) / t["fy"]),
            "c_px": max(abs(K[0, 2] - t["cx"]), abs(K[1, 2] - t["cy"])),
        }

    Rt = np.array(truth["R"])
    Tt = np.array(truth["T"])
    dR = R.T @ Rt
    ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return {
        "left": cam(K1, truth["left"]),
        "right": cam(K2, truth["right"]),
        "T_mm": float(np.linalg.norm(T - Tt)),
        "R_deg": float(ang),
    }


def opencv_stereo(views, board, size, reps):
    """calibrateCamera x 2 + stereoCalibrate on views with both sides; (errors input, ms, rms)."""
    cols, rows, sq = board["cols"], board["rows"], board["square_mm"]
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * sq
    both = [(l, r) for l, r in views if l is not None and r is not None]
    objs = [obj] * len(both)
    L = [l.reshape(-1, 1, 2).astype(np.float32) for l, _ in both]
    R = [r.reshape(-1, 1, 2).astype(np.float32) for _, r in both]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)

    def run():
        _, K1, D1, _, _ = cv2.calibrateCamera(objs, L, size, None, None, criteria=crit)
        _, K2, D2, _, _ = cv2.calibrateCamera(objs, R, size, None, None, criteria=crit)
        rms, K1, D1, K2, D2, Rcv, Tcv, _, _ = cv2.stereoCalibrate(
            objs, L, R, K1, D1, K2, D2, size, flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit
        )
        return rms, rig_from_cv(K1, D1, K2, D2, Rcv, Tcv)

    t, (rms, rig) = median_time(run, reps)
    return rig, t * 1e3, rms, len(both)


def main():
    args = sys.argv[1:]
    if not args:
        sys.exit(__doc__)
    d = Path(args[0])
    out_json = args[args.index("--json") + 1] if "--json" in args else None
    reps = 3
    truth = json.loads((d / "truth.json").read_text())
    ours = json.loads((d / "ours.json").read_text())
    board = truth["board"]
    cols, rows = board["cols"], board["rows"]
    size = (truth["rig"]["left"]["width"], truth["rig"]["left"]["height"])
    imgs = [
        [cv2.imread(str(d / f), cv2.IMREAD_GRAYSCALE) for f in pair] for pair in truth["files"]
    ]
    tr = [[np.array(v["left"]), np.array(v["right"])] for v in truth["views"]]

    detectors = {
        "findChessboardCornersSB": detect_sb(0),
        "findChessboardCornersSB+ACCURACY": detect_sb(cv2.CALIB_CB_ACCURACY),
        "findChessboardCorners+cornerSubPix": detect_classic,
    }
    results = {}
    for name, fn in detectors.items():
        errs, times, views, found = [], [], [], 0
        for i, pair in enumerate(imgs):
            got = []
            for s, img in enumerate(pair):
                t, c = median_time(lambda: fn(img, (cols, rows)), reps)
                times.append(t)
                if c is None:
                    got.append(None)
                    continue
                found += 1
                c2, e = best_order(c.reshape(-1, 2).astype(np.float64), tr[i][s], cols, rows)
                errs.extend(e.tolist())
                got.append(c2)
            views.append(tuple(got))
        rms = float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")
        rig, ms, crms, nboth = opencv_stereo(views, board, size, reps)
        results[name] = {
            "found": found,
            "corner_rms_px": rms,
            "detect_ms_per_image": statistics.median(times) * 1e3,
            "calibration": {
                "errors": calib_errors(rig[0], rig[2], rig[4], rig[5], truth["rig"]),
                "ms": ms,
                "rms_px": crms,
                "views": nboth,
            },
        }

    # OpenCV's calibration on our corners (separates the detector from the calibration), and on
    # the exact projections (the floor: what noise-free corners would give).
    def arr(v):
        return None if v is None else np.array(v, dtype=np.float64)

    mine = [(arr(v["left"]), arr(v["right"])) for v in ours["corners"]]
    rig, ms_mine, _, _ = opencv_stereo(mine, board, size, reps)
    on_ours = calib_errors(rig[0], rig[2], rig[4], rig[5], truth["rig"])
    exact = [(v[0], v[1]) for v in tr]
    rig, ms, crms, nboth = opencv_stereo(exact, board, size, reps)
    floor = calib_errors(rig[0], rig[2], rig[4], rig[5], truth["rig"])

    n_img = 2 * len(imgs)
    o = ours
    oc = o["calibration"]
    print(f"{len(imgs)} stereo views ({n_img} images {size[0]}x{size[1]}), board {cols}x{rows}"
          f"x{board['square_mm']} mm, noise sigma {truth['noise_sigma']} grey levels\n")
    print("Corner detection (RMS error vs exact projections; time per image, one thread)")
    print(f"| {'detector':<36} | found | corner RMS (px) | x ours | ms/image | x ours |")
    print(f"|{'-'*38}|-------|-----------------|--------|----------|--------|")
    print(f"| {'gelstereo':<36} | {o['found']:>2}/{n_img} | {o['corner_rms_px']:>15.4f} |   1.00 |"
          f" {o['detect_ms_per_image']:>8.2f} |   1.00 |")
    if "refined_corner_rms_px" in o:
        print(f"| {'gelstereo refined (calibrated lens)':<36} | {o['found']:>2}/{n_img} |"
              f" {o['refined_corner_rms_px']:>15.4f} |"
              f" {o['refined_corner_rms_px']/o['corner_rms_px']:>6.2f} |        - |      - |")
    for name, r in results.items():
        print(f"| {name:<36} | {r['found']:>2}/{n_img} | {r['corner_rms_px']:>15.4f} |"
              f" {r['corner_rms_px']/o['corner_rms_px']:>6.2f} | {r['detect_ms_per_image']:>8.2f} |"
              f" {r['detect_ms_per_image']/o['detect_ms_per_image']:>6.2f} |")
    print("\nStereo calibration (errors vs truth; f: max relative error of fx, fy; c: max principal"
          " point error; R: rotation angle error)")
    print(f"| {'corners -> calibration':<60} | f L rel | f R rel | c L px | c R px |  T mm  |  R deg  |   ms  |")
    print(f"|{'-'*62}|---------|---------|--------|--------|--------|---------|-------|")

    def row(name, e, ms):
        print(f"| {name:<60} | {e['left']['f_rel']:.1e} | {e['right']['f_rel']:.1e} |"
              f" {e['left']['c_px']:>6.3f} | {e['right']['c_px']:>6.3f} | {e['T_mm']:>6.4f} |"
              f" {e['R_deg']:>7.5f} | {ms:>5.0f} |")

    row("gelstereo -> gelstereo (Zhang + joint LM, refinement)", oc["errors"], oc["ms"])
    for name, r in results.items():
        row(f"{name} -> OpenCV stereoCalibrate", r["calibration"]["errors"], r["calibration"]["ms"])
    row("gelstereo -> OpenCV stereoCalibrate", on_ours, ms_mine)
    row("exact corners -> OpenCV stereoCalibrate (floor)", floor, ms)
    if "ms_one_calibration" in oc:
        print(f"\nOne gelstereo calibration alone on the final corners: {oc['ms_one_calibration']:.0f} ms"
              f" ({oc['ms_one_calibration']/ms_mine:.1f}x OpenCV's on them); gelstereo's rotation std"
              f" {oc['rotation_std_deg']:.5f} deg")
    if out_json:
        ours_summary = {k: v for k, v in ours.items() if k != "corners"}
        Path(out_json).write_text(json.dumps(
            {"opencv": results, "ours": ours_summary, "opencv_on_ours": on_ours, "floor": floor},
            indent=2))


if __name__ == "__main__":
    main()
