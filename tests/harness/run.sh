#!/usr/bin/env bash
# Accuracy on images gelstereo did not render (issue 14): the independent renderer in
# ../shared/harness (its own NumPy ray tracer, sharing no code with gelstereo) renders rest and
# probe recordings of a flat and a curved design; `gelstereo convert` turns them into our
# recordings and configurations (from the scene's geometry, never its true values); then
#   - the daemon's start-up self-calibration on the rest recording must not fall back to the
#     nominal values, and
#   - `gelstereo evaluate` on the probe must meet the bounds tests/harness/check.py states.
# Skips with a message (exit 0) where ../shared/harness is absent.
#
#   tests/harness/run.sh                 # HARNESS_DIR, HARNESS_VENV, HARNESS_OUT override
set -euo pipefail
cd "$(dirname "$0")/../.."
harness="${HARNESS_DIR:-../shared/harness}"
if [ ! -f "$harness/sim.py" ]; then
  echo "SKIP: the independent harness is not at $harness (set HARNESS_DIR); accuracy on images gelstereo did not render is not checked"
  exit 0
fi
export HARNESS_VENV="${HARNESS_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/gelstereo-harness/venv}"
bash "$harness/setup.sh"
py="$HARNESS_VENV/bin/python"
tgt="${CARGO_TARGET_DIR:-target}"
cargo build --release --quiet --bin gelstereo
bin="$tgt/release/gelstereo"
out="${HARNESS_OUT:-$tgt/harness}"
mkdir -p "$out"
# Sizes kept small for CI (the harness renders ~10 s a frame per camera on 2 cores); the report
# in BENCHMARKS.md uses 16 rest frames and 24 probe frames.
rest_frames="${HARNESS_REST_FRAMES:-12}"
probe_frames="${HARNESS_PROBE_FRAMES:-8}"
for s in tip biotip; do
  for scene in rest probe; do
    frames=$rest_frames; [ $scene = probe ] && frames=$probe_frames
    run="$out/$s-$scene-$frames"
    if [ ! -f "$run/scene.json" ]; then
      rm -rf "$run"
      "$py" "$harness/sim.py" --sensor $s --scene $scene --seed 1 --frames "$frames" --out "$run" >/dev/null
    fi
    "$bin" convert "$run" -o "$out/$s-$scene.rec" --config-out "$out/$s.toml" --force >/dev/null
  done
  # The daemon's start-up, no reference, on the rest recording (its default rest frames).
  rm -f "$out/$s-cal.json"
  timeout 300 "$bin" run --no-ros --source replay "$out/$s-rest.rec" --fast --sensor "$out/$s.toml" \
    --calibration "$out/$s-cal.json" --log info > "$out/$s-run.log" 2>&1 || true
  "$bin" evaluate --config "$out/$s.toml" "$out/$s-probe.rec" --rest "$out/$s-rest.rec" \
    --json "$out/$s-evaluate.json" > "$out/$s-evaluate.txt" 2>&1 \
    || { cat "$out/$s-evaluate.txt"; echo "harness check: evaluate failed on $s"; exit 1; }
done
# Boards alone (`calibrate ummr`, the paper's UMMR) on its checkerboard scene, pressed in at its
# shallow tilts: the deviations must cover the errors (they were 7-15 sigma off, see
# BENCHMARKS.md "Boards at the harness's shallow tilts"). ~1 s a frame.
board_frames="${HARNESS_BOARD_FRAMES:-16}"
for s in palm2 biotip; do
  run="$out/$s-checkerboard-$board_frames"
  if [ ! -f "$run/scene.json" ]; then
    rm -rf "$run"
    "$py" "$harness/sim.py" --sensor $s --scene checkerboard --seed 1 --frames "$board_frames" --out "$run" >/dev/null
  fi
  "$bin" convert "$run" -o "$out/$s-board.rec" --config-out "$out/$s-board.toml" --force >/dev/null
  "$bin" calibrate ummr --config "$out/$s-board.toml" --out "$out/$s-ummr.json" --force "$out/$s-board.rec" \
    > "$out/$s-ummr.txt" 2>&1 || { cat "$out/$s-ummr.txt"; echo "harness check: calibrate ummr failed on $s"; exit 1; }
  # Its true values, only to judge the errors.
  cp "$run/scene.json" "$out/$s-board-scene.json"
done
# The joint calibration (the same boards with the rest recording above): its corners' bias,
# alike on neighbours, once left BioTip's plate index 3.2 reported sigma off.
"$bin" calibrate ummr --config "$out/biotip-board.toml" --rest "$out/biotip-rest.rec" \
  --out "$out/biotip-joint.json" --force "$out/biotip-board.rec" > "$out/biotip-joint.txt" 2>&1 \
  || { cat "$out/biotip-joint.txt"; echo "harness check: the joint calibration failed on biotip"; exit 1; }
python3 tests/harness/check.py "$out" tip biotip --boards palm2 biotip --joint biotip
