"""The cell split over three hosts grinds exactly as on one host.

The hosts are network namespaces (tests/netns.py): arms (router, simhw,
controller), gpu (lcfa, gcsp), ops (vision, sequencer, recorder), each
started from its deploy/hosts files, and `decompgrind grind` run on the ops
host as an operator runs it. The same lockstep episode on one host (the
command's own process set on loopback) runs alongside; the two results
must agree field for field: a lockstep run is a pure function of its seed,
wherever its processes are.
"""
from __future__ import annotations

import netns
from netns import SHORT_EPISODE, Lab, comparable, differences, one_host_grind

from decompgrind.services.recorder.files import iter_raw
from decompgrind.shared import codec

WORKPIECE, METHOD, SEED = "WP-S1", "csp-hyb", 3


def test_three_hosts_grind_exactly_like_one(tmp_path):
    netns.require()
    # the one-host run goes alongside: the machine is shared, and the two must not depend on timing anyway
    reference = one_host_grind(WORKPIECE, METHOD, SEED, SHORT_EPISODE, tmp_path / "one-host")
    try:
        with Lab(tmp_path / "lab", overrides=SHORT_EPISODE) as lab:
            # each service runs inside its own host's namespace
            for host, hs in lab.hosts.items():
                for service in hs.services:
                    assert lab.net.host_of_pid(hs.pid(service)) == host, (service, host)
            split = lab.grind(WORKPIECE, METHOD, SEED)
            assert split["returncode"] == 0, split.get("error") or split
            recordings = sorted(lab.recordings.glob(f"*{split['id']}*.mcap"))
        one = reference.result()
    finally:
        reference.kill()
    assert one["returncode"] == 0, one.get("error") or one
    assert split["ok"] and split["segments"] and split["updates"] == 1
    assert comparable(split) == comparable(one), differences(comparable(split), comparable(one))[:20]
    # the ops host recorded the episode: every segment's follower states crossed the hosts into it
    assert len(recordings) == 1
    ticks = [codec.decode(data)["t"] for topic, data, _ in iter_raw(recordings[0])
             if topic == "grind/cell0/hw/follower/state"]
    start, end = split["segments"][0]["figures"]["t_start"], split["segments"][0]["figures"]["t_end"]
    assert sum(start <= t <= end for t in ticks) >= round((end - start) * 1000)
