#!/usr/bin/env bash
# The ROS 2 checks of .ci/run: rclpy (PyPI's Kilted wheels, Fast DDS) against a running
# publisher, the MCAP recording read by Python's mcap and rosbags, the launch files, and the
# systemd units. Everything that starts a DDS participant runs in a network namespace with only
# loopback, so no discovery traffic leaves the host.
#
#   tests/interop/run.sh                      # the daemon replaying a simulated recording
#   INTEROP_PUBLISHER='target/release/examples/ros_publish {rec}' INTEROP_TOLERANCE_MM=0.01 \
#     tests/interop/run.sh                    # another publisher; {rec} is the recording
set -euo pipefail
cd "$(dirname "$0")/../.."
fail() { echo "ROS interop FAILED: $*" >&2; exit 1; }
netns=(unshare -n sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$0" "$@"')
command -v unshare >/dev/null && command -v ip >/dev/null || fail "needs unshare (util-linux) and ip (iproute2)"
[ "$(id -u)" = 0 ] || fail "needs root for unshare -n (a loopback-only network namespace)"

venv=.venv-ros
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv" || fail "cannot create $venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/interop/requirements.txt \
  || fail "cannot install the ROS 2 wheels (tests/interop/requirements.txt)"
# The real `launch` (no wheel on PyPI): vendored, its dependencies are in requirements.txt.
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
  tests/interop/vendor/launch tests/interop/vendor/launch_xml \
  || fail "cannot install the vendored launch and launch_xml (tests/interop/vendor)"

tgt="${CARGO_TARGET_DIR:-target}"
# The wheels are Kilted: build the daemon for the same distribution.
cargo build --release --quiet --bin gelstereo --features ros-kilted || fail "cargo build gelstereo"

out="$tgt/interop"
rec="$out/palm2-press"
mkdir -p "$out"
# palm2 has markers that only one camera sees: lost markers (NaN, is_dense false) get exercised.
# 45 frames: the 0.5 s rest lead-in (15 frames) for the start-up, then 30 frames of presses.
"$tgt/release/gelstereo" simulate --config palm2 --scene press --frames 45 --fast --force --out "$rec" >/dev/null \
  || fail "simulate"
# The second daemon's: a gel at rest, so that a recalibration at run time succeeds.
rest="$out/tip-rest"
"$tgt/release/gelstereo" simulate --config tip --scene rest --frames 45 --fast --force --out "$rest" >/dev/null \
  || fail "simulate (rest)"

# The daemon self-calibrates on the recording's first (rest) frames, then replays it in a loop;
# The tolerance bounds calibration plus detection error on every marker of a cloud: typically under
# 0.1 mm, but a marker at a deep indenter's edge is detected up to about 0.6 mm off (frame 22 of
# this recording, since presses follow a 0.5 s rest lead-in), hence 1 mm.
default_publisher="$tgt/release/gelstereo run --source replay --loop {rec} --calibration $out/calibration.json"
publisher="${INTEROP_PUBLISHER:-$default_publisher}"
publisher="${publisher//\{rec\}/$rec}"
tol="${INTEROP_TOLERANCE_MM:-1.0}"
# shellcheck disable=SC2086  # the publisher command line is split into words on purpose
# With another publisher, only what any publisher of ~/markers must do (--basic).
basic=(); [ -z "${INTEROP_PUBLISHER:-}" ] || basic=(--basic)
timeout -k 10 300 "${netns[@]}" "$venv/bin/python" tests/interop/ros_interop.py \
  --recording "$rec" --rest-recording "$rest" --work "$out/b" --tolerance-mm "$tol" --timeout 30 \
  "${basic[@]}" -- $publisher \
  || fail "rclpy interop (tests/interop/ros_interop.py), see the FAIL lines above"

# Discovery range on the wire: a veth pair in an empty namespace (its own, not the loopback-only
# one: the check builds the "Ethernet" interface itself). About 20 s.
timeout -k 10 120 unshare -n "$venv/bin/python" tests/interop/check_discovery.py -- \
  "$tgt/release/gelstereo" run --source replay --loop "$rec" --calibration "$out/calibration.json" \
  || fail "discovery range (tests/interop/check_discovery.py)"

rm -f "$out/markers.mcap"
# Real-time replay in a loop for 6 s, then SIGTERM: the daemon drains and closes the file (timeout
# itself reports 124 when it had to send the signal).
rc=0
timeout -s TERM -k 10 6 "${netns[@]}" "$tgt/release/gelstereo" run --source replay --loop "$rec" \
  --calibration "$out/calibration.json" --record "$out/markers.mcap" 2>/dev/null || rc=$?
[ "$rc" = 0 ] || [ "$rc" = 124 ] || fail "recording $out/markers.mcap with gelstereo run --record (exit $rc)"
timeout 120 "$venv/bin/python" tests/interop/check_mcap.py "$out/markers.mcap" --recording "$rec" \
  --tolerance-mm 1.0 --min-clouds 5 \
  || fail "the MCAP file does not read back (tests/interop/check_mcap.py)"

"$venv/bin/python" tests/interop/check_launch.py || fail "launch files (tests/interop/check_launch.py)"

if command -v systemd-analyze >/dev/null; then
  systemd/verify.sh || fail "systemd-analyze verify or security of systemd/*.service"
else
  echo "systemd-analyze not installed: the units were not verified"
fi
