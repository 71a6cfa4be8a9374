"""Message schemas: what every key carries, checked at every receiver.

A schema is a dict of field name -> checker. ``validate(name, msg)`` returns
the message (vectors normalised to tuples of float) or raises
``BadMessage`` naming the field. Unknown extra fields are allowed (forward
compatible within one version); missing required ones are not.

Units: arm state in SI (m, m/s, N); geometry (planes, clouds, workpieces)
in millimetres in the workpiece frame P. Axis index 0 = normal X (into the
belt), 1 = tangential Z (belt motion). z = (x, dx, f) per axis, laid out as
[x0, x1, dx0, dx1, f0, f1].
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from .codec import BadMessage

Checker = Callable[[str, Any], Any]

_MAX_ABS = 1e9  # nothing physical on the bus is larger; bigger means garbage


def num(lo: float = -_MAX_ABS, hi: float = _MAX_ABS) -> Checker:
    def check(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadMessage(f"{name}: expected a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise BadMessage(f"{name}: not finite ({value})")
        if not lo <= value <= hi:
            raise BadMessage(f"{name}: {value} outside [{lo}, {hi}]")
        return value
    return check


def integer(lo: int = 0, hi: int = 2**62) -> Checker:
    def check(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadMessage(f"{name}: expected an integer, got {type(value).__name__}")
        if not lo <= value <= hi:
            raise BadMessage(f"{name}: {value} outside [{lo}, {hi}]")
        return value
    return check


def text(choices: tuple[str, ...] | None = None, max_len: int = 4096) -> Checker:
    def check(name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise BadMessage(f"{name}: expected a string, got {type(value).__name__}")
        if len(value) > max_len:
            raise BadMessage(f"{name}: string longer than {max_len}")
        if choices is not None and value not in choices:
            raise BadMessage(f"{name}: {value!r} not one of {', '.join(choices)}")
        return value
    return check


def flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise BadMessage(f"{name}: expected true/false, got {type(value).__name__}")
    return value


def vec(n: int, lo: float = -_MAX_ABS, hi: float = _MAX_ABS) -> Checker:
    """A short vector of n finite floats (msgpack list or small ndarray)."""
    def check(name: str, value: Any) -> tuple[float, ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise BadMessage(f"{name}: expected a list of {n} numbers, got {type(value).__name__}")
        if len(value) != n:
            raise BadMessage(f"{name}: expected {n} numbers, got {len(value)}")
        out = []
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise BadMessage(f"{name}[{i}]: expected a number, got {type(item).__name__}")
            item = float(item)
            if not math.isfinite(item):
                raise BadMessage(f"{name}[{i}]: not finite ({item})")
            if not lo <= item <= hi:
                raise BadMessage(f"{name}[{i}]: {item} outside [{lo}, {hi}]")
            out.append(item)
        return tuple(out)
    return check


def floats(max_len: int = 100000) -> Checker:
    """A list of finite floats of any length up to max_len."""
    def check(name: str, value: Any) -> tuple[float, ...]:
        if isinstance(value, np.ndarray):
            value = value.reshape(-1).tolist()
        if not isinstance(value, (list, tuple)) or len(value) > max_len:
            raise BadMessage(f"{name}: expected a list of at most {max_len} numbers")
        return vec(len(value))(name, value)
    return check


# a point cloud's rows (~40 k per observation; a 1 MP sensor's view fits)
MAX_CLOUD_ROWS = 1 << 20


def array(cols: int | None, dtypes: tuple[str, ...] = ("<f4", "<f8"), max_rows: int = MAX_CLOUD_ROWS,
          min_rows: int = 0) -> Checker:
    """An (N, cols) ndarray of finite numbers (cols=None: 1-D)."""
    def check(name: str, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise BadMessage(f"{name}: expected an array, got {type(value).__name__}")
        if value.dtype.str not in dtypes:
            raise BadMessage(f"{name}: dtype {value.dtype.str} not in {dtypes}")
        want_ndim = 1 if cols is None else 2
        if value.ndim != want_ndim or (cols is not None and value.shape[1] != cols):
            raise BadMessage(f"{name}: shape {value.shape}, expected (N{'' if cols is None else f', {cols}'})")
        if not min_rows <= value.shape[0] <= max_rows:
            raise BadMessage(f"{name}: {value.shape[0]} rows outside [{min_rows}, {max_rows}]")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise BadMessage(f"{name}: contains NaN or inf")
        return value
    return check


def mapping(schema: dict[str, Checker] | None = None) -> Checker:
    """A nested map, checked against a sub-schema when one is given."""
    def check(name: str, value: Any) -> dict:
        if not isinstance(value, dict):
            raise BadMessage(f"{name}: expected a map, got {type(value).__name__}")
        return _check_fields(schema, value, prefix=f"{name}.") if schema else value
    return check


def list_of(item: Checker, max_len: int = 1024) -> Checker:
    def check(name: str, value: Any) -> list:
        if not isinstance(value, (list, tuple)) or len(value) > max_len:
            raise BadMessage(f"{name}: expected a list of at most {max_len} items")
        return [item(f"{name}[{i}]", v) for i, v in enumerate(value)]
    return check


class OptionalField:
    """Marks a field as optional (absent or None is fine)."""

    def __init__(self, checker: Checker):
        self.checker = checker


def _check_fields(schema: dict[str, Any], msg: dict, prefix: str = "") -> dict:
    out = dict(msg)
    for field, checker in schema.items():
        if isinstance(checker, OptionalField):
            if msg.get(field) is None:
                continue
            checker = checker.checker
        elif field not in msg:
            raise BadMessage(f"{prefix}{field}: missing")
        out[field] = checker(prefix + field, msg[field])
    return out


# --- schemas ---------------------------------------------------------------

T = num(0.0)          # cell time, seconds
SEQ = integer(0)      # tick index on the cell clock
POSE = vec(6, -10.0, 10.0)   # [X, Y, Z (m), rx, ry, rz (rad, rotation vector)]
ZSTATE = vec(6, -1e4, 1e4)   # [x0, x1, dx0, dx1, f0, f1]
PLANE = vec(3, -1e4, 1e4)    # cutting surface c = [theta, psi (rad), x (mm)]
METHODS = ("policy", "hybrid", "speed", "demonstrate")
CLOCKS = ("wall", "lockstep")

SCHEMAS: dict[str, dict[str, Any]] = {
    # simhw / arm backend -> everyone, 1 kHz
    "ArmState": {
        "t": T, "seq": SEQ,
        "x": vec(2, -10.0, 10.0), "dx": vec(2, -100.0, 100.0), "f": vec(2, -1e4, 1e4),
        "pose": POSE,
        "stopped": OptionalField(flag),          # braked: stale command, e-stop or protective stop
        "protective": OptionalField(text(max_len=256)),   # protective stop latched: why (needs hw/unlock)
    },
    # controller -> arm, 1 kHz. u: force-dimension input per axis (N).
    "ArmCommand": {
        "t": T, "seq": SEQ, "u": vec(2, -1e4, 1e4), "pose_target": POSE,
        "mode": OptionalField(text(max_len=64)),   # the controller's mode (demonstrator cue)
    },
    # simulated demonstrator's hand force on the leader
    "Operator": {"t": T, "seq": SEQ, "f": vec(2, -1e4, 1e4), "active": OptionalField(flag)},
    # controller introspection, 1 kHz
    "CtlState": {
        "t": T, "seq": SEQ, "mode": text(), "z_f": ZSTATE, "z_l": ZSTATE,
        "plane": OptionalField(PLANE), "c_con": OptionalField(num()), "err": OptionalField(num()),
        "segment": OptionalField(text()),
    },
    "CtlEvent": {"t": T, "kind": text(), "detail": OptionalField(text()), "segment": OptionalField(text())},
    "CtlStats": {"t": T},
    # queryable ctl/segment: request and reply
    "SegmentRequest": {
        "id": text(max_len=128), "method": text(METHODS), "plane": PLANE,
        "timeout_s": num(0.0, 1e5),
        "duration_s": OptionalField(num(0.0, 1e5)),     # hybrid: fixed grinding duration
        "speed_mm_s": OptionalField(num(0.0, 100.0)),   # speed: constant normal speed
        "force_n": OptionalField(num(0.0, 100.0)),      # hybrid: normal force reference
        "lead_mm": OptionalField(num(-1e4, 1e4)),       # current leading face n.p (from the cloud)
        "ft_limit_n": OptionalField(num(0.0, 100.0)),   # overrides the configured force limit (lower only)
    },
    "SegmentReply": {
        "id": text(max_len=128), "reason": text(), "ok": flag, "figures": mapping(),
    },
    # queryable ctl/move: move the follower to a pose (approach/retract/viewpoints)
    "MoveRequest": {"pose": POSE, "timeout_s": OptionalField(num(0.0, 1e4))},
    "MoveReply": {"reason": text(), "ok": flag, "t": T},
    # lcfa -> controller, 20 Hz (every `decimation` ticks)
    "Setpoint": {"t": T, "seq": SEQ, "t_state": T, "z_l_hat": ZSTATE, "model_id": text(max_len=256)},
    "Estop": {"t": OptionalField(num()), "reason": text()},
    # simulation only: load a workpiece and reset arms, solid and noise
    "ResetRequest": {"workpiece": text(max_len=4096), "seed": integer(0)},
    "ResetReply": {"ok": flag, "workpiece": text(), "t": T},
    # simulation only: clear an arm's protective stop (a UR's "unlock protective stop")
    "UnlockRequest": {"arm": text(("leader", "follower", "both"))},
    "UnlockReply": {"ok": flag, "unlocked": list_of(text(("leader", "follower")), 2), "detail": text(), "t": T},
    # simulated 3D sensor: queryable hw/sensor/capture
    "CaptureRequest": {"view": integer(0, 1000)},
    "CaptureReply": {
        "t": T, "view": integer(0, 1000), "points": array(3, ("<f4",)),
        "sensor_pose": POSE,          # sensor frame -> world, metres / rotation vector
        "follower_pose": POSE,        # follower (workpiece frame P) -> world at capture
        "dwell_s": num(0.0, 1e4),     # cell time the view took (motion + exposure)
    },
    # vision
    "ObserveRequest": {"views": OptionalField(integer(1, 64)),
                       "workpiece": OptionalField(text(max_len=4096)),    # crop bounds: shipped name or TOML path
                       "episode": OptionalField(text(max_len=256))},      # what registration learnt is kept within one
    "ObserveReply": {"id": text(), "n": integer(0), "compute_s": num(0.0), "tour_s": num(0.0), "t": T},
    "Cloud": {"t": T, "id": text(), "points": array(3, ("<f4",)), "frame": text(), "views": integer(0)},
    # gcsp
    "PlanRequest": {
        "cloud": array(3, ("<f4", "<f8"), min_rows=1), "target": array(3, ("<f4", "<f8"), min_rows=1),
        "horizon": OptionalField(integer(1, 16)), "seed": OptionalField(integer(0)),
        "target_planes": OptionalField(array(4, ("<f8", "<f4"))),
        "overcut_ok": OptionalField(flag),      # the part was ground: it may lie below the target somewhere
    },
    "PlanReply": {
        "planes": array(3, ("<f8",)), "chamfer": floats(16), "removal": floats(16),
        "predicted_error": num(), "plan_s": num(0.0),
    },
    # sequencer
    "SeqStatus": {
        "t": T, "k": integer(0), "phase": text(), "method": text(), "episode": text(),
        "shape_error": OptionalField(num()), "elapsed_s": num(0.0),
    },
    "Episode": {"id": text(), "state": text(("start", "end")), "workpiece": text(), "method": text(),
                "seed": integer(0), "t": T},
    # queryable seq/run: one whole episode; options are EpisodeConfig fields (services/sequencer)
    "RunRequest": {"workpiece": text(max_len=4096), "method": text(max_len=64), "seed": integer(0),
                   "model": OptionalField(text(max_len=4096)), "protocol": OptionalField(text(("loop", "single"))),
                   "options": OptionalField(mapping())},
    "RunReply": {"result": mapping()},
    # generic: <service>/config and <service>/status replies are free maps
    "Any": {},
}


def validate(schema: str, msg: dict) -> dict:
    """Check ``msg`` against a named schema; returns the normalised message."""
    return _check_fields(SCHEMAS[schema], msg)


def zstate(x: tuple | list, dx: tuple | list, f: tuple | list) -> tuple[float, ...]:
    """Pack per-axis position, velocity and force into z = [x0, x1, dx0, dx1, f0, f1]."""
    return (float(x[0]), float(x[1]), float(dx[0]), float(dx[1]), float(f[0]), float(f[1]))
