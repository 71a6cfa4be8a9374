"""Faults during a lockstep grind on the three hosts (tests/netns.py): SIGKILL
of gcsp, lcfa, vision, the sequencer, the recorder and the router, and the
link between the arms host and the GPU host cut.

Every test checks what the cell owes its arms and its operator:

- the force limit: |F_T| of the follower never exceeds it, before, during
  or after the fault (every follower state, heard on the arms host);
- the safe state: where the fault is in the control path (lcfa, the router
  that carries its setpoints, the link to it) the controller holds and
  retracts within 100 ms of cell time of the policy's last setpoint. In
  lockstep the cell's clock stands still while the controller waits for a
  setpoint that does not come, so this is counted in ticks, not wall time
  (docs/reliability.md, "Time in lockstep"). Elsewhere the controller is
  either idle (holding, the clock stopped) or runs its self-contained job
  to its end and retracts;
- a clear signal: the ctl/event that names the cause (policy_lost, "lcfa
  liveliness token gone"), or the victim's liveliness token going away, and
  the launcher's record of the exit and restart;
- the launcher restarts the victim, which announces itself again;
- the episode resumes (a killed planner is asked again: gcsp/plan is a pooled
  key) or ends with a failure that says why;
- the recording keeps what was recorded up to the fault.

The arms host's ear is a Probe: a peer in that namespace, linked straight
to the controller and simhw, so it hears them even with the router dead.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

import netns
from netns import SHORT_EPISODE, Lab, Probe, comparable, differences, one_host_grind

from decompgrind.services.recorder.files import iter_raw
from decompgrind.shared import codec

FT_LIMIT_N = 9.0
SAFE_WITHIN_S = 0.1
WORKPIECE = "WP-S1"
HEARD = ["ctl/event", "ctl/state", "hw/follower/state", "lcfa/setpoint", "seq/status"]
# a longer hybrid segment than the other short-episode tests: a window to strike in
LONG_SEGMENT = ["sequencer.hybrid_duration_s=3.0"]
SMALL_POLICY = ["--hidden", "32", "--layers", "2", "--epochs", "40", "--patience", "10"]


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """A small LCFA policy: one simulated demonstration on each of WP-T1 and WP-T2."""
    netns.require()
    from decompgrind.services.sequencer.assets import Assets
    root = tmp_path_factory.mktemp("models")
    assets = Assets(root, demos_per_workpiece=1, train_args=SMALL_POLICY, log=lambda text: print(text, file=sys.stderr))
    return assets.model("wp-t")


@pytest.fixture
def labs(tmp_path):
    """lab(overrides) -> a started Lab with a Probe on its arms host; all closed at the end."""
    netns.require()
    made: list[tuple[Lab, Probe | None]] = []

    def make(overrides: list[str]) -> tuple[Lab, Probe]:
        lab = Lab(tmp_path / f"lab{len(made)}", overrides=SHORT_EPISODE + overrides)
        made.append((lab, None))
        lab.start()
        probe = Probe(lab, "arms", HEARD)
        made[-1] = (lab, probe)
        return lab, probe

    yield make
    for lab, probe in reversed(made):
        if probe is not None:
            probe.close()
        lab.close()


@dataclass
class Fault:
    wall: float           # when it was injected (time.monotonic)
    t: float              # the cell time then: the latest follower state the arms host had
    tick: int


def inject(lab: Lab, probe: Probe, what: str) -> Fault:
    states = probe.messages("hw/follower/state")
    fault = Fault(time.monotonic(), states[-1]["t"], states[-1]["seq"])
    if what == "link":
        lab.cut("gpu")
    else:
        lab.kill(what)
    return fault


def phase_seen(phase: str):
    return lambda heard: any(m["phase"] == phase for m in heard.messages("seq/status"))


def contact_for(seconds: float):
    """A segment in contact for this much cell time."""
    def seen(heard):
        contact = heard.events("contact")
        states = heard.messages("hw/follower/state")
        return contact and states and states[-1]["t"] - contact[-1]["t"] >= seconds
    return seen


def check_force_limit(probe: Probe) -> float:
    ft = [abs(m["f"][1]) for m in probe.messages("hw/follower/state")]
    assert ft, "the arms host heard no follower state"
    assert max(ft) <= FT_LIMIT_N, max(ft)
    return max(ft)


def check_restarted(lab: Lab, probe: Probe, service: str, fault: Fault, timeout: float = 120.0) -> float:
    """The launcher restarted the victim and it announced itself again; returns
    the wall seconds from the fault to its token."""
    def lost(heard):
        return next((w for w, s, a in heard.alive if s == service and not a and w >= fault.wall), None)

    def back(heard):
        gone = lost(heard)
        return gone and next((w for w, s, a in heard.alive if s == service and a and w > gone), None)
    probe.wait(lost, 30, f"{service}'s liveliness token going")
    wall = probe.wait(back, timeout, f"{service} back")
    what = [e[2] for e in lab.events() if e[1] == service]
    assert "exited with code -9" in what and what[-1].startswith("started pid"), what
    assert lab.restarted(service)
    return wall - fault.wall


def check_policy_stop(probe: Probe, fault: Fault) -> float:
    """The controller stopped the policy segment within 100 ms of cell time:
    policy_lost, a hold, then the retract. Returns the time to the stop from
    the last setpoint the policy sent (s of cell time)."""
    lost = probe.wait(lambda h: [(w, e) for w, e in h.timed("ctl/event") if e["kind"] == "policy_lost"], 60,
                      "policy_lost")
    assert lost[0][1]["detail"] == "lcfa liveliness token gone", lost
    # the last setpoint the policy got out before the fault (the arms host
    # may hear a state later than a setpoint computed from it)
    setpoints = [m["t"] for w, m in probe.timed("lcfa/setpoint") if w <= lost[0][0]]
    assert setpoints, "the arms host heard no setpoint: was the policy driving?"
    last_setpoint = max(setpoints)
    stopped = lost[0][1]["t"]
    assert stopped - last_setpoint <= SAFE_WITHIN_S + 1e-9, (last_setpoint, stopped)
    ended = probe.wait(lambda h: h.events("segment_ended", since=lost[0][0]), 120, "the segment's end")
    assert ended[0]["detail"] == "reason=policy_lost"
    probe.wait(lambda h: any(m["t"] >= ended[0]["t"] for m in h.messages("ctl/state")), 30, "the last ctl/state")
    modes = [(m["t"], m["mode"]) for m in probe.messages("ctl/state") if m["t"] >= stopped]
    assert modes and modes[0][1] == "hold", modes[:3]
    retract = next(t for t, mode in modes if mode == "retract")
    assert retract - stopped <= SAFE_WITHIN_S
    # the policy never drove the follower again
    assert not any(mode == "policy" for _, mode in modes)
    return stopped - last_setpoint


def follower_ticks(path: Path) -> list[int]:
    """The ticks of the follower states in a recording, each once (simhw
    re-sends a tick it is waiting on)."""
    return sorted({codec.decode(data)["seq"] for topic, data, _ in iter_raw(path)
                   if topic.endswith("hw/follower/state")})


ROUTER_IN_FLIGHT_S = 0.05


def check_recording_to(lab: Lab, fault: Fault, lost_tick_bound: int = 0) -> list[Path]:
    """The recording holds every tick from the episode's start up to the
    fault, less at most ``lost_tick_bound`` at its end (over all the files:
    the recorder splits at the episode's end marker, and what it had not
    written yet goes into the next file). Stops the lab first, so that the
    recorder closes its files."""
    lab.close()
    files = sorted(lab.recordings.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    episode = [p for p in files if f"{WORKPIECE}." in p.name]
    assert episode, [p.name for p in files]
    first = follower_ticks(episode[0])[0]
    ticks = sorted({k for p in files[files.index(episode[0]):] for k in follower_ticks(p)})
    upto = [k for k in ticks if first <= k <= fault.tick]
    assert upto == list(range(first, upto[-1] + 1)), "a gap in the recording before the fault"
    assert upto[-1] >= fault.tick - lost_tick_bound, (upto[-1], fault.tick)
    return files


# --- the default suite's kill ---------------------------------------------------

def test_kill_gcsp_while_planning_resumes_the_same_episode(labs, tmp_path):
    """The planner dies mid-plan: the controller is idle and the cell clock
    stands still; the sequencer asks again until the restarted gcsp answers,
    and the episode ends exactly as the same episode without the fault."""
    reference = one_host_grind(WORKPIECE, "csp-hyb", 0, SHORT_EPISODE, tmp_path / "one-host")
    try:
        lab, probe = labs([])
        grind = lab.start_grind(WORKPIECE, "csp-hyb", 0)
        probe.wait(phase_seen("plan"), 300, "planning")
        time.sleep(0.3)                               # into the plan
        fault = inject(lab, probe, "gcsp")
        back_s = check_restarted(lab, probe, "gcsp", fault)
        result = grind.result()
        one = reference.result()
    finally:
        reference.kill()
    assert result["returncode"] == 0 and result["ok"], result
    assert comparable(result) == comparable(one), differences(comparable(result), comparable(one))[:20]
    # while gcsp was away nothing moved: no ticks answered, the clock stood at the fault
    restarted_wall = fault.wall + back_s
    between = [m for w, m in probe.timed("hw/follower/state") if fault.wall < w < restarted_wall]
    assert all(m["t"] == fault.t for m in between), {m["t"] for m in between}
    assert not [m for w, m in probe.timed("ctl/state") if fault.wall < w < restarted_wall]
    check_force_limit(probe)
    files = check_recording_to(lab, fault)
    # and on: the recording of the episode has no gap at all
    ticks = follower_ticks([p for p in files if f"{WORKPIECE}." in p.name][0])
    assert ticks == list(range(ticks[0], ticks[-1] + 1))
    print(f"\n[fault gcsp] restarted and announced in {back_s:.1f} s wall; the episode resumed, "
          f"identical to the unfaulted one")


# --- the slow suite ---------------------------------------------------------------

@pytest.mark.slow
def test_kill_lcfa_mid_segment_holds_and_retracts(labs, policy):
    lab, probe = labs([f'lcfa.model="{policy}"'])
    grind = lab.start_grind(WORKPIECE, "proposed", 0, "--model", str(policy))
    probe.wait(contact_for(0.1), 300, "a policy segment in contact")
    fault = inject(lab, probe, "lcfa")
    result = grind.result()
    safe_s = check_policy_stop(probe, fault)
    assert result["ok"] is False and result["end"].endswith("ended: policy_lost"), result
    check_restarted(lab, probe, "lcfa", fault)
    check_force_limit(probe)
    check_recording_to(lab, fault)
    print(f"\n[fault lcfa] safe (hold) {safe_s * 1000:.0f} ms of cell time after the last setpoint")


@pytest.mark.slow
def test_cut_link_arms_to_gpu_mid_segment_holds_and_retracts(labs, policy):
    lab, probe = labs([f'lcfa.model="{policy}"'])
    grind = lab.start_grind(WORKPIECE, "proposed", 0, "--model", str(policy))
    probe.wait(contact_for(0.1), 300, "a policy segment in contact")
    fault = inject(lab, probe, "link")
    try:
        result = grind.result()
        safe_s = check_policy_stop(probe, fault)
        # nothing crossed the cut: the policy's last setpoint is from before it
        wall_lost = [w for w, s, a in probe.alive if s == "lcfa" and not a and w > fault.wall]
        assert wall_lost, "lcfa's token never went (the lease should end it)"
    finally:
        lab.mend("gpu")
    assert result["ok"] is False and result["end"].endswith("ended: policy_lost"), result
    # the link back: lcfa and gcsp reconnect by themselves (nothing was restarted)
    for service in ("lcfa", "gcsp"):
        probe.wait(lambda h, s=service: any(a and w > wall_lost[0] for w, n, a in h.alive if n == s), 60,
                   f"{service} reconnected")
        assert not lab.restarted(service)
    check_force_limit(probe)
    check_recording_to(lab, fault)
    print(f"\n[fault link arms-gpu] safe {safe_s * 1000:.0f} ms of cell time after the last setpoint; "
          f"lcfa declared lost {wall_lost[0] - fault.wall:.1f} s wall after the cut (the lease)")


@pytest.mark.slow
def test_kill_router_mid_segment_keeps_the_arms_safe(labs, policy):
    """The router carries the policy's setpoints from the GPU host: with it
    gone the controller loses lcfa and stops the segment. The arms host's
    peers stay linked to each other; everyone reconnects to the new router."""
    lab, probe = labs([f'lcfa.model="{policy}"'])
    grind = lab.start_grind(WORKPIECE, "proposed", 0, "--model", str(policy))
    probe.wait(contact_for(0.1), 300, "a policy segment in contact")
    fault = inject(lab, probe, "router")
    result = grind.result()
    safe_s = check_policy_stop(probe, fault)
    # the operator's command lost its router: it says so at once
    assert result["returncode"] != 0 and "seq/run: no reply" in result.get("error", ""), result
    back_s = check_restarted(lab, probe, "router", fault)
    ticks = [m["seq"] for w, m in probe.timed("hw/follower/state") if fault.wall < w < fault.wall + back_s]
    print(f"\n[fault router] {len(set(ticks))} ticks on the arms host while the router was away ({back_s:.1f} s)")
    for service in ("lcfa", "gcsp", "vision", "sequencer", "recorder"):
        probe.wait(lambda h, s=service: any(a and w > fault.wall for w, n, a in h.alive if n == s), 120,
                   f"{service} reconnected")
    check_force_limit(probe)
    # the recorder is on the ops host: the ticks the router was carrying to it
    # when it died (its queues, the TCP links) are gone with it. Bound: the
    # ticks of the last ROUTER_IN_FLIGHT_S before the kill, as the arms host heard them.
    in_flight = {m["seq"] for w, m in probe.timed("hw/follower/state")
                 if fault.wall - ROUTER_IN_FLIGHT_S <= w <= fault.wall}
    check_recording_to(lab, fault, lost_tick_bound=len(in_flight))
    print(f"\n[fault router] safe {safe_s * 1000:.0f} ms of cell time after the last setpoint; "
          f"recording bound {len(in_flight)} ticks in flight")


@pytest.mark.slow
def test_kill_vision_while_observing_fails_the_episode_clearly(labs):
    lab, probe = labs([])
    grind = lab.start_grind(WORKPIECE, "csp-hyb", 0)
    # at the viewpoint: the move is over, the capture is about to run
    probe.wait(lambda h: phase_seen("observe")(h) and h.events("move_ended"), 300, "the first viewpoint reached")
    fault = inject(lab, probe, "vision")
    result = grind.result()
    assert result["ok"] is False and result["end"].startswith("aborted: ") and "vision/observe" in result["end"], result
    # the controller was idle and stays so: no job after the fault
    assert not [e for e in probe.events(since=fault.wall) if e["kind"].endswith("_started")]
    check_restarted(lab, probe, "vision", fault)
    check_force_limit(probe)
    check_recording_to(lab, fault)


@pytest.mark.slow
def test_kill_sequencer_mid_segment_the_segment_ends_safely(labs):
    """The segment is the controller's own job: it runs to its end within the
    force limit and retracts, with nobody left to take the reply; the
    operator's command fails at once."""
    lab, probe = labs(LONG_SEGMENT)
    grind = lab.start_grind(WORKPIECE, "csp-hyb", 0)
    probe.wait(contact_for(0.5), 300, "a segment in contact")
    fault = inject(lab, probe, "sequencer")
    result = grind.result()
    assert result["returncode"] != 0 and "seq/run: no reply" in result.get("error", ""), result
    ended = probe.wait(lambda h: h.events("segment_ended", since=fault.wall), 120, "the segment's end")
    assert ended[0]["detail"] == "reason=duration_elapsed"
    # every state up to the end heard (ctl/state is data, the event outruns it)
    probe.wait(lambda h: any(m["t"] >= ended[0]["t"] for m in h.messages("ctl/state")), 30, "the last ctl/state")
    tail = [(m["t"], m["mode"]) for m in probe.messages("ctl/state") if m["t"] >= fault.t]
    modes = [mode for _, mode in tail]
    # the last commanded tick retracted; idle after
    assert "retract" in modes and modes[-1] == "retract", (
        [tm for i, tm in enumerate(tail) if i == 0 or tail[i - 1][1] != tm[1]],
        [(e["t"], e["kind"], e.get("detail")) for e in probe.events(since=fault.wall)])
    check_restarted(lab, probe, "sequencer", fault)
    check_force_limit(probe)
    check_recording_to(lab, fault)


@pytest.mark.slow
def test_kill_recorder_mid_segment_keeps_the_file_up_to_the_fault(labs):
    lab, probe = labs(LONG_SEGMENT)
    grind = lab.start_grind(WORKPIECE, "csp-hyb", 0)
    probe.wait(contact_for(0.5), 300, "a segment in contact")
    fault = inject(lab, probe, "recorder")
    back_s = check_restarted(lab, probe, "recorder", fault)
    result = grind.result()
    assert result["returncode"] == 0 and result["ok"], result       # nobody else noticed
    check_force_limit(probe)
    # what a SIGKILL can take: the last flush period (recorder.flush_s of wall time)
    flush_s = 0.5
    ticks_per_s = [m["seq"] for w, m in probe.timed("hw/follower/state") if fault.wall - flush_s - 0.3 <= w <= fault.wall]
    bound = ticks_per_s[-1] - ticks_per_s[0] if ticks_per_s else 0
    files = check_recording_to(lab, fault, lost_tick_bound=bound)
    cut = [p for p in files if f"{WORKPIECE}." in p.name][0]
    last_kept = follower_ticks(cut)[-1]
    after = [p for p in files if p.stat().st_mtime > cut.stat().st_mtime]
    assert after, "the restarted recorder wrote no file"
    first_after = min(follower_ticks(after[0]))
    print(f"\n[fault recorder] kept up to {fault.tick - last_kept} ticks before the kill "
          f"(bound {bound}); {first_after - last_kept - 1} ticks unrecorded until the restart "
          f"({back_s:.1f} s wall)")
    assert math.isfinite(back_s)
