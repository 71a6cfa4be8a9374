"""`decompgrind run router`: a Python Zenoh session in router mode.

It routes for every client and peer of the cell (zenohd does the same job,
this one needs nothing beyond the Python package). It holds the liveliness
token alive/router and answers router/config and router/status.
"""
from __future__ import annotations

from decompgrind.shared.runtime import Node


def run(node: Node) -> None:
    node.status_extra = lambda: {"zid": str(node.session.zid()), "mode": "router"}
    node.announce()
    node.wait()
