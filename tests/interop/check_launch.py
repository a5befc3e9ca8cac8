#!/usr/bin/env python3
"""launch/gelstereo.launch.py and .xml run by the real `launch` 3.7.1 (tests/interop/ros2_launch.py,
as `ros2 launch` runs them), with a stand-in executable that records its command line: both
files must give the daemon exactly the command a robotics engineer asked for, including the
issue's `-p image_rate_hz:=5 -r markers:=/hand/thumb/points` through `ros_args`. (The real
daemon started through the launch file is checked by ros_interop.py.)

    .venv-ros/bin/python tests/interop/check_launch.py     # a python with launch installed

Ends with 'launch: N passed, N failed'.
"""
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

from common import Report

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
FILES = [ROOT / "launch" / "gelstereo.launch.py", ROOT / "launch" / "gelstereo.launch.xml"]
RUN = ["run", "--config"]


def launch(file, args, work, timeout=60):
    """Runs `file` with `args` (NAME:=VALUE); returns (exit status, output, recorded argv)."""
    out = work / "argv.json"
    out.unlink(missing_ok=True)
    fake = work / "fake-gelstereo"
    fake.write_text(f"#!{sys.executable}\nimport json, sys\n"
                    f"open({str(out)!r}, 'w').write(json.dumps(sys.argv[1:]))\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    p = subprocess.run([sys.executable, str(HERE / "ros2_launch.py"), str(file), f"executable:={fake}"] + args,
                       capture_output=True, text=True, timeout=timeout, cwd=work)
    argv = json.loads(out.read_text()) if out.exists() else None
    return p.returncode, p.stdout + p.stderr, argv


def main():
    r = Report()
    work = Path(tempfile.mkdtemp(prefix="gelstereo-launch-"))
    params = work / "thumb.yaml"
    cases = [
        ("defaults", [],
         RUN + ["/etc/gelstereo/daemon.toml", "--ros-args", "-r", "__ns:=/", "-r", "__node:=gelstereo"]),
        ("the issue's command line",
         ["config:=/etc/gelstereo/thumb.toml", "namespace:=/hand", "node:=thumb",
          f"params_file:={params}", "ros_args:=-p image_rate_hz:=5 -r markers:=/hand/thumb/points"],
         RUN + ["/etc/gelstereo/thumb.toml", "--ros-args", "-r", "__ns:=/hand", "-r", "__node:=thumb",
                "--params-file", str(params), "-p", "image_rate_hz:=5", "-r", "markers:=/hand/thumb/points"]),
        ("ros_args split as a shell splits it, a leading --ros-args dropped",
         ["ros_args:=--ros-args -p 'gate.min_markers:=40' --log-level \"warn\""],
         RUN + ["/etc/gelstereo/daemon.toml", "--ros-args", "-r", "__ns:=/", "-r", "__node:=gelstereo",
                "-p", "gate.min_markers:=40", "--log-level", "warn"]),
    ]
    for file in FILES:
        for what, args, want in cases:
            def check(file=file, args=args, want=want):
                code, out, argv = launch(file, args, work)
                assert code == 0, f"exit {code}: {out[-800:]}"
                assert argv == want, f"command {argv}\n   wanted {want}"
                return " ".join(argv[2:])
            r.check(f"{file.name}: {what}", check)

        def bad_quotes(file=file):
            code, out, argv = launch(file, ["ros_args:=-p 'unclosed"], work)
            assert code != 0 and argv is None, f"exit {code}, command {argv}"
            line = next((x for x in out.splitlines() if "ros_args" in x and "quotation" in x), None)
            assert line, out[-800:]
            return "refused: " + line.strip()
        r.check(f"{file.name}: unbalanced quotes in ros_args are an error", bad_quotes)
    shutil.rmtree(work, ignore_errors=True)
    sys.exit(r.finish("launch"))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONDONTWRITEBYTECODE", "1")
    main()
