#!/usr/bin/env python3
"""`ros2 launch FILE [NAME:=VALUE ...]` for the tests: ros2launch needs launch_ros, which is
not on PyPI, so this does what its `launch_a_launch_file` does (a LaunchService given the
arguments, the file included through AnyLaunchDescriptionSource) with the real `launch` and
`launch_xml` packages (3.7.1, vendored in tests/interop/vendor/ and installed into the venv
by run.sh). SIGINT and SIGTERM stop it as they stop `ros2 launch`.
"""
import os
import sys


def main(argv):
    if not argv or ":=" in argv[0]:
        sys.exit("usage: ros2_launch.py FILE [NAME:=VALUE ...]")
    path, args = argv[0], argv[1:]
    bad = [a for a in args if ":=" not in a]
    if bad:
        sys.exit(f"ros2_launch.py: {bad[0]!r} is not NAME:=VALUE")
    # A sourced ROS installation sets this; the launch frontends find their grammar through it.
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    import launch
    from launch.actions import IncludeLaunchDescription
    from launch.launch_description_sources import AnyLaunchDescriptionSource

    service = launch.LaunchService(argv=args, noninteractive=True)
    service.include_launch_description(launch.LaunchDescription([
        IncludeLaunchDescription(AnyLaunchDescriptionSource(path),
                                 launch_arguments=[tuple(a.split(":=", 1)) for a in args]),
    ]))
    return service.run()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
