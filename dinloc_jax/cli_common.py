"""Options several `dinloc` subcommands share."""

from __future__ import annotations


def add_ray_arguments(p) -> None:
    """`--workers N` and `--ray-address HOST:PORT` on the parser `p`."""
    p.add_argument("--workers", type=int, default=1,
                   help="Ray workers on this machine (default 1: in this process, Ray not started)")
    p.add_argument("--ray-address", default=None,
                   help="join an existing Ray cluster (`ray start --head` prints the address), e.g. 10.0.0.5:6379")
