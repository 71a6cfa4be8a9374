"""The arm-backend interface (in the spirit of LeRobot's robot classes).

A backend owns the two arms. Everything crosses it as the graph's own
message dicts: ``ArmState`` in, ``ArmCommand`` out (shared/messages.py).

- ``connect()``: open the connection; the arms are held, not moved.
- ``read(timeout) -> (leader_state, follower_state) | None``: wall clock:
  the latest states (None until both arms have reported); lockstep: blocks
  until the states of a new tick have arrived (None on timeout).
- ``send(leader_cmd, follower_cmd) -> (leader_applied, follower_applied)``:
  what was actually applied after the backend's own limits.
- ``stop()``: bring both arms to rest now (faults, e-stop, shutdown).
- ``disconnect()``: release the arms and the connection.
- ``features``: what the backend offers, a set of strings:
  ``lockstep`` (can run on the cell clock), ``paced`` (its ``send`` keeps
  the control period itself, so the loop must not pace again),
  ``publishes_state`` (the controller must publish hw/{arm}/state for the
  rest of the cell: the arms live inside this process), ``operator``
  (a simulated demonstrator is on the leader), ``protective_stop``.
- ``take_events() -> [(kind, detail)]``: what happened on the arms since
  the last call (protective stops, watchdog faults), for ``ctl/event``.
- ``wait_period() -> lateness_s``: paced backends end each cycle here.
- ``last_arrival``: monotonic time at which the latest state arrived.
"""
from __future__ import annotations

import abc
from typing import Any


class BackendError(RuntimeError):
    """The arms cannot be reached or refused a command."""


class ArmBackend(abc.ABC):
    features: frozenset[str] = frozenset()
    last_arrival: float = 0.0

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def read(self, timeout: float) -> tuple[dict, dict] | None: ...

    @abc.abstractmethod
    def send(self, leader_cmd: dict, follower_cmd: dict) -> tuple[dict, dict]: ...

    @abc.abstractmethod
    def stop(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    def wait_period(self) -> float:
        """Paced backends only (feature ``paced``): end the cycle, wait for the
        next period; returns the lateness of the cycle's work (s)."""
        raise BackendError(f"{type(self).__name__} does not pace the loop; the service's pacer does")

    def wake(self) -> None:
        """Make a blocked read() return early (a request or an e-stop came)."""

    def take_events(self) -> list[tuple[str, str]]:
        return []

    def status(self) -> dict[str, Any]:
        return {}


def make_backend(name: str, node, cfg: dict) -> ArmBackend:
    """The backend the settings name: ``simhw`` or ``ur``."""
    if name == "simhw":
        from .backends.simhw import SimhwBackend
        return SimhwBackend(node, write_thread=cfg["realtime"]["write_thread"])
    if name == "ur":
        from .backends.ur import UrBackend
        return UrBackend(cfg)
    from decompgrind.shared.settings import SettingsError
    raise SettingsError(f"controller.backend: {name!r} is not one of simhw, ur")
