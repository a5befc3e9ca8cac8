#!/usr/bin/env python3
"""Bounds on gelstereo's results on the independent harness's images (tests/harness/run.sh).

For each design: the daemon's start-up must calibrate (never fall back to nominal values its fit
beats); `evaluate`'s MBSC must beat the nominal values, be within RATIO of the oracle (the true
parameters on the same detections; None where the design is information-limited, see
BENCHMARKS.md), predict its own MEDE within a factor PREDICTED, and report deviations that cover
its parameter errors (|error| <= Z sigma). With `--boards DESIGN...`, UMMR from the boards alone
must report deviations that cover its errors too, and with `--joint DESIGN...` the joint
calibration of those boards and the rest markers. Prints every figure it judges, then what failed.
"""
import json
import sys
from pathlib import Path

# design: largest MBSC MEDE / oracle; None where information-limited (Tip: its plate and gel
# are equally thick, and the rest markers leave two floors; its bound is the `crb` row).
RATIO = {"tip": None, "biotip": 1.3, "palm1": 1.3, "palm2": 1.3}
PREDICTED = 2.0  # predicted MEDE within this factor of the measured one
# Where information-limited the prediction covers both floors and one draw can land far below
# it: there it must only not be overconfident (predicted >= measured / PREDICTED).
Z = 3.0  # largest |parameter error| / reported deviation


def boards(out: Path, s: str, failures: list, kind: str = "ummr") -> None:
    """UMMR from the boards alone (`ummr`), or with the rest markers (`joint`): every parameter
    within Z of its reported deviation."""
    what = {"ummr": "boards alone (calibrate ummr)", "joint": "joint (calibrate ummr --rest)"}[kind]
    cal = json.loads((out / f"{s}-{kind}.json").read_text())
    truth = json.loads((out / f"{s}-board-scene.json").read_text())["true_params"]
    worst = (0.0, None)
    for p in cal["parameters"]:
        t, sd = truth.get(p["name"]), p.get("std")
        if t is None:
            continue
        if sd is None or not sd > 0:
            failures.append(f"{s} {kind}: {p['name']} has no deviation")
            continue
        z = (p["value"] - t) / sd
        if abs(z) > abs(worst[0]):
            worst = (z, p["name"])
    print(f"{s}: {what}: largest |error|/std {worst[0]:+.2f} ({worst[1]})")
    if abs(worst[0]) > Z:
        failures.append(f"{s} {kind}: {worst[1]} is off by {worst[0]:+.2f} reported sigma (bound {Z})")


def main() -> int:
    out = Path(sys.argv[1])
    args = sys.argv[2:]
    joint_designs = []
    if "--joint" in args:
        k = args.index("--joint")
        args, joint_designs = args[:k], args[k + 1 :]
    board_designs = []
    if "--boards" in args:
        k = args.index("--boards")
        args, board_designs = args[:k], args[k + 1 :]
    failures = []
    for s in board_designs:
        boards(out, s, failures)
    for s in joint_designs:
        boards(out, s, failures, "joint")
    for s in args:
        log = (out / f"{s}-run.log").read_text(errors="replace")
        started = [l for l in log.splitlines() if "self-calibration" in l]
        print(f"{s}: start-up: " + (started[-1].strip() if started else "(no self-calibration line)"))
        if "NOMINAL" in log or not any(
            k in log for k in ("self-calibration passed the gate", "self-calibration used")
        ):
            failures.append(f"{s}: the daemon's start-up did not use its self-calibration (see {out}/{s}-run.log)")
        rep = json.loads((out / f"{s}-evaluate.json").read_text())
        methods = {m["name"]: m for m in rep["methods"]}
        checks = {c["name"]: c for c in rep["calibrations"]}
        mbsc, nominal, oracle = methods["mbsc"], methods["nominal"], methods["oracle"]
        c = checks["mbsc"]
        print(
            f"{s}: MEDE mbsc {mbsc['mede_mm']:.4f} mm ({mbsc['ratio_to_oracle']:.2f}x oracle "
            f"{oracle['mede_mm']:.4f}), nominal {nominal['mede_mm']:.4f} mm; predicted MEDE "
            f"{c['predicted_mede_mm']}, predicted calibration error {c['predicted_mm']}; largest "
            f"|error|/std {c['worst_z']} ({c['worst_parameter']})"
        )
        if not mbsc["mede_mm"] < nominal["mede_mm"]:
            failures.append(f"{s}: MBSC does not beat the nominal values")
        limit = RATIO[s]
        if limit is not None and not mbsc["ratio_to_oracle"] <= limit:
            failures.append(f"{s}: MBSC at {mbsc['ratio_to_oracle']:.2f}x the oracle (bound {limit}x)")
        p = c["predicted_mede_mm"]
        upper = PREDICTED if limit is not None else float("inf")
        crb = checks.get("crb", {}).get("predicted_mede_mm")
        if crb is not None:
            print(f"{s}: Cramer-Rao bound of this data (MEDE an efficient estimator reaches): {crb:.4f} mm")
            if limit is None and not mbsc["mede_mm"] <= max(1.5 * oracle["mede_mm"], crb):
                failures.append(f"{s}: MBSC {mbsc['mede_mm']:.4f} mm above both 1.5x the oracle and the bound {crb:.4f}")
        if p is None or not (1 / PREDICTED <= p / mbsc["mede_mm"] <= upper):
            failures.append(f"{s}: predicted MEDE {p} not within {PREDICTED}x of the measured {mbsc['mede_mm']:.4f}")
        if c["worst_z"] is None or abs(c["worst_z"]) > Z:
            failures.append(f"{s}: {c['worst_parameter']} is off by {c['worst_z']} reported sigma (bound {Z})")
    for f in failures:
        print("FAILED:", f)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
