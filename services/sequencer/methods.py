"""The grinding methods of the paper, selectable by name.

A method is two choices: where the cutting planes come from, and how the
controller grinds each plane (the ``ctl/segment`` method). Everything a
method needs at run time that is not fixed here (which policy lcfa serves,
the Demo-Speed speed, a replayed demonstration) is resolved by whoever starts
the episode (``decompgrind grind`` / ``experiment``) and passed in
``EpisodeConfig``.

Plane sources:
  gcsp    the planner (GCSP), observing every ``observe_every`` planning steps;
  random  a random plane within the planner's angle limits (Rand-Hyb);
  replay  the plane sequence and per-plane durations of a recorded continuous
          demonstration (BCIL: no planner, grinding for the demonstration's
          duration);
  faces   the target's faces one after another without observing in between
          (the continuous whole-workpiece demonstration BCIL is trained on).

The RQ2 protocol on the simple workpieces (one plane, the target's, ground
once without observation or planning) is a protocol of the episode
(``EpisodeConfig.protocol = "single"``), not a method: every method can be
run that way.
"""
from __future__ import annotations

from dataclasses import dataclass

PLANE_SOURCES = ("gcsp", "random", "replay", "faces")
CONTROLS = ("policy", "hybrid", "speed", "demonstrate")


@dataclass(frozen=True)
class Method:
    name: str
    planes: str                  # one of PLANE_SOURCES
    control: str                 # the ctl/segment method, one of CONTROLS
    model: str | None = None     # the policy it needs (a key of TRAINING_SETS)
    speed_from: str | None = None  # Demo-Speed: the training workpiece whose demonstration speed it uses
    summary: str = ""

    @property
    def needs_policy(self) -> bool:
        return self.control == "policy"


# Which demonstrations each policy is trained on (see experiment.py).
TRAINING_SETS = {
    "wp-t": "5 single-plane demonstrations on each of WP-T1 and WP-T2 (the paper's LCFA data)",
    "wp-e1": "continuous whole-workpiece demonstrations on WP-E1 (BCIL)",
    "wp-e-all": "continuous whole-workpiece demonstrations on WP-E1, WP-E2 and WP-E3 (BCIL-all)",
    "wp-e1-gcsp": "demonstrations of the GCSP-segmented removal shapes of WP-E1 (RQ4 'Training WP-E')",
}

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("proposed", "gcsp", "policy", model="wp-t",
           summary="GCSP planes, LCFA (trained on WP-T) grinds each until the surface is reached"),
    Method("rand-hyb", "random", "hybrid",
           summary="random planes, force-limited hybrid control for a fixed duration each"),
    Method("csp-hyb", "gcsp", "hybrid",
           summary="GCSP planes, force-limited hybrid control for a fixed duration each"),
    Method("bcil", "replay", "policy", model="wp-e1",
           summary="no GCSP: a policy trained on continuous WP-E1 demonstrations, run for the demonstration's duration"),
    Method("bcil-all", "replay", "policy", model="wp-e-all",
           summary="as bcil, trained on continuous WP-E1..E3 demonstrations"),
    Method("demo-speed-1", "gcsp", "speed", speed_from="WP-T1",
           summary="GCSP planes, constant normal speed = the demonstration speed on WP-T1"),
    Method("demo-speed-2", "gcsp", "speed", speed_from="WP-T2",
           summary="GCSP planes, constant normal speed = the demonstration speed on WP-T2"),
    Method("proposed-wpe", "gcsp", "policy", model="wp-e1-gcsp",
           summary="as proposed, LCFA trained on GCSP-segmented WP-E1 demonstrations (RQ4)"),
    Method("demonstrate", "gcsp", "demonstrate",
           summary="GCSP planes ground by the (simulated) demonstrator: collects RQ4's WP-E training data"),
    Method("demonstrate-faces", "faces", "demonstrate",
           summary="the demonstrator grinds the target's faces in a row, no planner: BCIL's continuous demonstrations"),
)}


class UnknownMethod(ValueError):
    pass


def get(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise UnknownMethod(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None
