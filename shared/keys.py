"""Key expressions: everything lives under grind/<cell>/."""
from __future__ import annotations

import re

PREFIX = "grind"
_CELL_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_CLAIM_RE = re.compile(r"^[0-9a-f]{32}$")


def check_cell(cell: str) -> str:
    if not _CELL_RE.match(cell):
        raise ValueError(f"cell name {cell!r}: use 1-64 letters, digits, '-' or '_'")
    return cell


def key(cell: str, rel: str) -> str:
    """Absolute key for a relative one: key('cell0', 'hw/leader/state')."""
    return f"{PREFIX}/{cell}/{rel}"


def relative(cell: str, absolute: str) -> str:
    head = f"{PREFIX}/{cell}/"
    if not absolute.startswith(head):
        raise ValueError(f"{absolute!r} is not under {head}")
    return absolute[len(head):]


def cell_of(absolute: str) -> str:
    """The cell of a full key grind/<cell>/..."""
    parts = str(absolute).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ValueError(f"{absolute!r} is not a cell key")
    return check_cell(parts[1])


def alive(cell: str, service: str) -> str:
    return key(cell, f"alive/{service}")


def claim(cell: str, claim_id: str) -> str:
    """The liveliness token a pool replica holds while it has a pooled query
    of ``cell`` queued or in hand (docs/reliability.md, "Planner pool")."""
    if not _CLAIM_RE.match(claim_id):
        raise ValueError(f"claim id {claim_id!r}: expected 32 lowercase hex digits")
    return key(cell, f"claim/{claim_id}")
