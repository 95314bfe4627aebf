"""``wing-inspect discovery``: a Fast DDS Discovery Server for graphs spread over several hosts.

Multicast discovery (the default) has every participant announce itself to every other: on a fleet network
with many drones and hosts that traffic grows with the square of the participants, and many networks do not
route multicast at all. With a discovery server each participant talks only to the server. This runs the
server binary that the ROS 2 wheels ship (``fast-discovery-server``) with their libraries on its path; every
process of the graph then needs ``ROS_DISCOVERY_SERVER=HOST:PORT`` (the nodes, the launcher, the drivers), on
whichever host it runs.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from wing_inspection.errors import WingInspectionError


def server_command(server_id: int, listen: str, port: int) -> tuple[list[str], dict[str, str]]:
    """The server's command line and environment (the wheels' shared libraries on ``LD_LIBRARY_PATH``)."""
    exe = Path(sys.prefix) / "bin" / "fast-discovery-server"
    if not exe.exists():
        found = shutil.which("fast-discovery-server") or shutil.which("fastdds")
        if not found:
            raise WingInspectionError("fast-discovery-server not found: it comes with the ros-jazzy Fast DDS wheels "
                                      "(make install) or a system ROS 2 (`fastdds discovery`)")
        exe = Path(found)
    site = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    libs = [str(Path(sys.prefix) / "lib"), *sorted(str(p) for p in site.glob("ros_fastrtps*.libs"))]
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = os.pathsep.join([*libs, *([env["LD_LIBRARY_PATH"]] if env.get("LD_LIBRARY_PATH") else [])])
    args = [str(exe), "discovery", "-i", str(server_id)] if exe.name == "fastdds" else [str(exe), "-i", str(server_id)]
    return [*args, "-l", listen, "-p", str(port)], env


def _in_range(lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is outside {lo}-{hi}")
        return value
    return parse


def _cmd_discovery(args: argparse.Namespace) -> int:
    cmd, env = server_command(args.server_id, args.listen, args.port)
    print(f"Fast DDS Discovery Server {args.server_id} on {args.listen}:{args.port}; in every process of the graph: "
          f"export ROS_DISCOVERY_SERVER={args.listen if args.listen != '0.0.0.0' else 'THIS_HOST'}:{args.port}",
          flush=True)
    os.execve(cmd[0], cmd, env)   # the server runs in this process until Ctrl-C
    return 0   # pragma: no cover - execve does not return


def add_parsers(sub) -> None:
    """The ``discovery`` subcommand."""
    p = sub.add_parser("discovery", help="run a Fast DDS Discovery Server (graphs over several hosts)",
                       description=__doc__.split("\n\n", 1)[1].replace("``", "`"))
    p.add_argument("--listen", default="0.0.0.0", help="address to listen on (default every interface)")
    p.add_argument("--port", type=_in_range(1, 65535), default=11811, help="UDP port (default 11811, Fast DDS's)")
    p.add_argument("--server-id", type=_in_range(0, 255), default=0, help="server id 0-255 (several servers for redundancy)")
    p.set_defaults(func=_cmd_discovery)
