"""Run episodes on a real process set from a command line verb.

``CellSession`` starts (or joins) router + services as OS processes over Zenoh,
lockstep by default, and runs episodes through the sequencer's ``seq/run``
queryable from a client session of its own, exactly as any other client
would. Optionally it records the follower's forces during an episode (the
force figure of RQ2) from that same session.
"""
from __future__ import annotations

import tomllib
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from decompgrind.services.launcher.procset import ProcessSet
from decompgrind.shared import codec, keys, messages, runtime
from decompgrind.shared import workpiece as workpiece_mod

# Every service of a simulated cell; the recorder only when recording.
CELL_SERVICES = ["simhw", "controller", "lcfa", "gcsp", "vision", "sequencer"]
CALIBRATION_FILE = Path(__file__).with_name("calibration.toml")


def calibration_overrides(path: Path = CALIBRATION_FILE, section: str = "simhw") -> list[str]:
    """The fitted simulator constants as --set overrides (docs/calibration.md),
    for simhw or, with ``section="ursim.cell"``, for the plant behind ursim."""
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    out = []

    def walk(prefix: str, table: dict) -> None:
        for key, value in table.items():
            if isinstance(value, dict):
                walk(f"{prefix}{key}.", value)
            else:
                out.append(f"{prefix}{key}={value!r}")
    walk("", data)
    if section != "simhw":
        out = [section + o[len("simhw"):] if o.startswith("simhw.") else o for o in out]
    return out


def ur_arms(services: list[str], overrides: list[str], config_file: str | None,
            calibrated: bool = True) -> tuple[list[str], list[str]]:
    """The same cell with the controller on the ur backend (the real ur_rtde)
    against two simulated URs: ursim in simhw's place, the calibrated plant
    behind it, and the settings ursim's own settings imply (its addresses,
    the 500 Hz period, the 20 Hz policy) before the caller's overrides."""
    from decompgrind.services.ursim.settings import controller_overrides
    from decompgrind.shared import settings
    arms = controller_overrides(settings.load("ursim", config_file, overrides)["ursim"])
    return (["ursim" if s == "simhw" else s for s in services],
            (calibration_overrides(section="ursim.cell") if calibrated else []) + arms + list(overrides))


class RunFailed(RuntimeError):
    pass


class ForceTrace:
    """Follower force samples (t, F_N, F_T) taken from hw/follower/state,
    every ``every``-th tick, while armed."""

    def __init__(self, every: int = 10):
        self.every = every
        self.samples: list[tuple[float, float, float]] = []
        self.armed = False

    def on_sample(self, sample) -> None:
        if not self.armed:
            return
        try:
            self.on_msg(codec.decode(sample.payload.to_bytes()))
        except codec.BadMessage:
            return

    def on_msg(self, msg: dict) -> None:
        """A decoded follower state (the in-process engine's path too)."""
        if not self.armed or msg.get("seq", 0) % self.every:
            return
        msg = messages.validate("ArmState", msg)
        if self.samples and self.samples[-1][0] == msg["t"]:
            return      # simhw re-sent a waiting tick (lockstep_republish_s of wall time): the same sample
        self.samples.append((msg["t"], -msg["f"][0], msg["f"][1]))

    def take(self) -> np.ndarray:
        out = np.array(self.samples, dtype=float).reshape(-1, 3)
        self.samples = []
        return out


class CellSession:
    engine = "bus"        # how the cell runs: its services as processes over Zenoh (services/engine: "inprocess")

    def __init__(self, *, clock: str = "lockstep", cell: str = "cell0", overrides: list[str] | None = None,
                 config_file: str | None = None, record: bool = False, log_dir: str | Path | None = None,
                 endpoint: str | None = None, start_timeout_s: float = 180.0, services: list[str] | None = None,
                 calibrated: bool = True, arms: str = "simhw"):
        """``arms="ur"``: the controller on the ur backend against ursim
        (wall clock only, as real arms; docs/hardware.md step 0)."""
        if arms not in ("simhw", "ur"):
            raise ValueError(f"arms must be 'simhw' or 'ur', got {arms!r}")
        if arms == "ur" and clock != "wall":
            raise ValueError("arms='ur' runs on the wall clock only (the RTDE robots have no lockstep)")
        self.cell, self.clock = cell, clock
        services = list(services or CELL_SERVICES)
        overrides = list(overrides or [])
        if arms == "ur":
            services, overrides = ur_arms(services, overrides, config_file, calibrated)
        # the calibrated simulator first, so that the caller's overrides win
        self.overrides = (calibration_overrides() if calibrated and arms == "simhw" else []) + overrides
        self.config_file = config_file
        self.record = record
        self.log_dir = log_dir
        self.endpoint = endpoint        # join a running set instead of starting one
        self.start_timeout_s = start_timeout_s
        self.services = services + (["recorder"] if record else [])
        self.procset: ProcessSet | None = None
        self.session = None
        self.force = ForceTrace()
        self._sub = None

    def __enter__(self) -> "CellSession":
        if self.endpoint is None:
            self.procset = ProcessSet(self.services, cell=self.cell, clock=self.clock, overrides=self.overrides,
                                      config_file=self.config_file, log_dir=self.log_dir, restart=False)
            self.procset.start(timeout=self.start_timeout_s)
            self.endpoint = self.procset.endpoint
        from decompgrind.services.launcher.procset import client_config
        import zenoh
        self.session = zenoh.open(client_config(self.endpoint))
        self._sub = self.session.declare_subscriber(keys.key(self.cell, "hw/follower/state"), self.force.on_sample)
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self._sub is not None:
                self._sub.undeclare()
            if self.session is not None:
                self.session.close()
        finally:
            if self.procset is not None:
                self.procset.stop()

    def query(self, rel: str, request: dict, timeout: float = 10.0) -> dict:
        return runtime.query(self.session, keys.key(self.cell, rel), request, timeout)

    def watch_status(self, on_msg: Callable[[dict], None]) -> Callable[[], None]:
        """Call ``on_msg`` with every seq/status; returns the undo."""
        def on_sample(sample) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes())
            except codec.BadMessage:
                return
            on_msg(msg)
        sub = self.session.declare_subscriber(keys.key(self.cell, "seq/status"), on_sample)
        return sub.undeclare

    def check_policy(self) -> dict:
        """lcfa's status, or RunFailed saying why it serves no policy."""
        try:
            status = self.query("lcfa/status", {}, timeout=10.0)
        except runtime.QueryFailed as exc:
            raise RunFailed(f"lcfa does not answer: {exc}") from None
        if not status.get("model"):
            raise RunFailed(f"lcfa serves no policy: {status.get('reason', 'unknown reason')}")
        return status

    def run(self, workpiece: str, method: str, seed: int = 0, protocol: str = "loop",
            options: dict | None = None, model: str | None = None, forces: bool = False,
            timeout_s: float = 7200.0, progress: Callable[[dict], None] | None = None) -> dict:
        """One episode; the sequencer's result map (plus ``forces`` when asked).
        ``progress`` gets every ``seq/status`` the episode publishes (its
        phases, cell time and shape error), from Zenoh's thread."""
        from . import methods
        if methods.get(method).needs_policy:
            self.check_policy()
        req: dict[str, Any] = {"workpiece": workpiece_mod.request_name(workpiece), "method": method, "seed": int(seed),
                               "protocol": protocol}
        if options:
            req["options"] = options
        if model:
            req["model"] = model
        self.force.take()
        self.force.armed = forces
        watch = None
        if progress is not None:
            def on_status(msg: dict) -> None:
                try:
                    progress(msg)
                except Exception:      # a progress line must never end the episode
                    pass
            watch = self.watch_status(on_status)
        try:
            reply = self.query("seq/run", req, timeout=timeout_s)
        except runtime.QueryFailed as exc:
            raise RunFailed(str(exc)) from None
        finally:
            self.force.armed = False
            if watch is not None:
                watch()
        result = dict(reply["result"])
        result["engine"] = self.engine
        if forces:
            result["forces"] = self.force.take()
        return result


def lcfa_model_override(model: str | Path | None) -> list[str]:
    """The setting that makes the lcfa service serve this checkpoint."""
    if model is None:
        return []
    return [f'lcfa.model="{Path(model).resolve()}"']


@contextmanager
def cell_for(model: str | Path | None, **kw) -> Iterator[CellSession]:
    overrides = list(kw.pop("overrides", [])) + lcfa_model_override(model)
    with CellSession(overrides=overrides, **kw) as cell:
        yield cell
