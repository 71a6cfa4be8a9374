"""Training data for LCFA, from MCAP recordings only.

A recording holds the raw channels of docs/architecture.md "Recordings
(MCAP)": topic = full key (``grind/<cell>/hw/follower/state``), msgpack
payloads in the shared codec. Episodes are the stretches between
``seq/episode`` start and end markers (in the recording's log order). Only
demonstrations (``method = "demonstrate"``) are used: in any other mode the
leader is not the person. A file without them (the recorder's file between
two episodes, a policy run) is skipped when other files have some.

With ``demonstrated_only``, only the steps the controller ran in
``demonstrate`` mode are targets (from ``hw/follower/command``'s ``mode``):
the moves between faces of a continuous demonstration, the approach and the
retract are the controller's, not the person's. They stay in the inputs, so
the recurrent state sees the stream as the service does, but carry no loss.
A recording without commands keeps every step as a target.

With ``end_at_demonstration``, each episode ends at its last demonstrated
tick: the controller's retract after the segment (0.2-0.7 s, 5 mm back, in
every demonstration) is neither input nor target. A policy never runs in
it, and learning it taught some policies to pull back after a few seconds
of contact, then run away with their own follower's speed (docs/lcfa.md,
"Why policies fail"). The approach before the segment stays.

Each episode's follower and leader streams go through the same
:class:`~decompgrind.services.lcfa.stream.Decimator` the service uses, which
gives policy-rate pairs (z_f at step t, z_l at step t+1) in sequences that
start where the service would reset its recurrent state. Besides phase 0
(``seq % 50 == 0``, what the service sees), the other phases of the same
stream are valid 20 Hz views of the demonstration and serve as extra
training sequences; validation uses phase 0 of held-out episodes only.
"""
from __future__ import annotations

import glob
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from decompgrind.shared import codec, messages
from decompgrind.shared.provenance import sha256_file

from .model import Normalization
from .stream import arm_z, decimate

DEMONSTRATION = "demonstrate"
_TOPIC = re.compile(r"^grind/([A-Za-z0-9_-]{1,64})/(hw/follower/state|hw/leader/state|hw/follower/command|seq/episode)$")


class DatasetError(ValueError):
    """Recordings that cannot make a training set; the text names the file and the problem."""


class NoDemonstration(DatasetError):
    """A recording without demonstration episodes (the recorder's file between
    two episodes, a policy run): skipped when others have some."""


@dataclass
class Episode:
    source: Path
    episode_id: str
    workpiece: str
    follower_seq: np.ndarray      # (N,) int64, arrival order
    follower_z: np.ndarray        # (N, 6)
    leader_seq: np.ndarray
    leader_z: np.ndarray
    # seqs whose command was in demonstrate mode; None: the recording has no commands
    demonstrated: frozenset | None = None
    end_seq: int | None = None    # the last demonstrated tick (end_at_demonstration); None: the whole episode

    @property
    def duration_s(self) -> float:
        return float(len(self.follower_seq)) / 1000.0


@dataclass
class Sequence:
    """One policy-rate sequence: inputs[t] = z_f at step t, targets[t] = z_l
    at step t+1 (NaN where the leader's step is missing)."""
    inputs: np.ndarray            # (T, 6)
    targets: np.ndarray           # (T, 6)
    episode: str
    phase: int


@dataclass
class Recording:
    path: Path
    sha256: str
    episodes: list[Episode]
    skipped: dict[str, int] = field(default_factory=dict)   # reason -> count


@dataclass
class Dataset:
    train: list[Sequence]
    val: list[Sequence]
    norm: Normalization
    output_lo: np.ndarray
    output_hi: np.ndarray
    recordings: list[dict]        # [{"path", "sha256", "episodes"}] for the checkpoint
    decimation: int
    train_episodes: list[str]
    val_episodes: list[str]
    skipped_files: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        steps = lambda seqs: int(sum(np.isfinite(s.targets).all(axis=1).sum() for s in seqs))
        return {"recordings": len(self.recordings), "train_episodes": len(self.train_episodes),
                "val_episodes": len(self.val_episodes), "train_sequences": len(self.train),
                "train_steps": steps(self.train), "val_steps": steps(self.val), "decimation": self.decimation,
                "skipped_files": len(self.skipped_files)}


def expand(patterns: list[str]) -> list[Path]:
    """Glob patterns (a directory means every .mcap under it) -> sorted unique files."""
    found: set[Path] = set()
    for pattern in patterns:
        p = Path(pattern)
        if p.is_dir():
            found.update(q for q in p.rglob("*.mcap") if q.is_file())
            continue
        found.update(Path(q) for q in glob.glob(pattern, recursive=True) if Path(q).is_file())
    if not found:
        raise DatasetError(f"no recordings match {' '.join(patterns)}")
    return sorted(found)


def read_recording(path: str | Path, cell: str | None = None, demonstrated_only: bool = False,
                   end_at_demonstration: bool = False) -> Recording:
    """The demonstration episodes of one MCAP file."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open: {exc.strerror}") from None
    with fh:
        try:
            reader = make_reader(fh)
            rows = _read_rows(reader, cell, path, demonstrated_only or end_at_demonstration)
        except DatasetError:
            raise
        except Exception as exc:  # the mcap reader raises many types on a damaged file
            raise DatasetError(f"{path}: not a readable MCAP recording: {type(exc).__name__}: {exc}") from None
    return _split_episodes(path, rows, demonstrated_only, end_at_demonstration)


def _read_rows(reader, cell: str | None, path: Path, with_commands: bool) -> dict:
    """Decode the raw channels (the follower's commands only when asked);
    bad payloads are counted, not fatal."""
    summary = reader.get_summary()
    topics = None
    if summary is not None:
        topics = [ch.topic for ch in summary.channels.values() if _TOPIC.match(ch.topic)
                  and (with_commands or not ch.topic.endswith("/hw/follower/command"))]
        cells = sorted({_TOPIC.match(t).group(1) for t in topics})
        if cell is None and len(cells) > 1:
            raise DatasetError(f"{path}: holds cells {', '.join(cells)}; say which one (--cell)")
        if not topics:
            raise NoDemonstration(f"{path}: no follower/leader state channels (grind/<cell>/hw/follower/state); "
                               "is this a raw DecompGrind recording?")
    rows: dict = {"follower": [], "leader": [], "episode": [], "commands": [], "skipped": {}, "cell": cell}
    for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        m = _TOPIC.match(channel.topic)
        if m is None:
            continue
        this_cell, rel = m.group(1), m.group(2)
        if rel == "hw/follower/command" and not with_commands:
            continue
        if rows["cell"] is None:
            rows["cell"] = this_cell
        elif this_cell != rows["cell"]:
            if cell is None:
                raise DatasetError(f"{path}: holds cells {rows['cell']} and {this_cell}; say which one (--cell)")
            continue
        if channel.message_encoding != "msgpack":
            _count(rows["skipped"], f"{channel.topic}: encoding {channel.message_encoding!r}")
            continue
        schema = {"seq/episode": "Episode", "hw/follower/command": "ArmCommand"}.get(rel, "ArmState")
        try:
            msg = messages.validate(schema, codec.decode(message.data))
        except codec.BadMessage as exc:
            _count(rows["skipped"], f"{rel}: {exc}")
            continue
        if rel == "seq/episode":
            rows["episode"].append((len(rows["follower"]), len(rows["leader"]), len(rows["commands"]), msg))
        elif rel == "hw/follower/command":
            rows["commands"].append((msg["seq"], msg.get("mode") == DEMONSTRATION))
        else:
            rows["follower" if rel == "hw/follower/state" else "leader"].append((msg["seq"], arm_z(msg)))
    return rows


def _count(table: dict, reason: str) -> None:
    table[reason] = table.get(reason, 0) + 1


def _split_episodes(path: Path, rows: dict, demonstrated_only: bool = True,
                    end_at_demonstration: bool = False) -> Recording:
    cell = rows["cell"] or "<cell>"
    starts = [msg for *_at, msg in rows["episode"] if msg["state"] == "start"]
    if not starts:
        raise NoDemonstration(f"{path}: no episodes (no seq/episode markers): not a demonstration recording")
    if not any(msg["method"] == DEMONSTRATION for msg in starts):
        methods = sorted({msg["method"] for msg in starts})
        raise NoDemonstration(f"{path}: no demonstration episodes (method {DEMONSTRATION!r}; found {', '.join(methods)})")
    if not rows["follower"]:
        raise DatasetError(f"{path}: no follower states on grind/{cell}/hw/follower/state")
    if not rows["leader"]:
        raise DatasetError(f"{path}: no leader states on grind/{cell}/hw/leader/state: a demonstration needs "
                           "both arms (recorded in demonstrate mode with the leader connected)")
    f_seq = np.array([s for s, _ in rows["follower"]], dtype=np.int64)
    f_z = np.array([z for _, z in rows["follower"]])
    l_seq = np.array([s for s, _ in rows["leader"]], dtype=np.int64)
    l_z = np.array([z for _, z in rows["leader"]])
    skipped = dict(rows["skipped"])
    commands = rows["commands"]
    spans = []
    open_ep = None
    for fi, li, ci, msg in rows["episode"]:
        if msg["state"] == "start":
            if open_ep is not None:
                _count(skipped, "episode started again before it ended")
            open_ep = (fi, li, ci, msg)
        elif open_ep is not None and open_ep[3]["id"] == msg["id"]:
            f0, l0, c0, start = open_ep
            open_ep = None
            if start["method"] != DEMONSTRATION:
                _count(skipped, f"episodes of method {start['method']!r}")
                continue
            spans.append((start["id"], start["workpiece"], f0, fi, l0, li, c0, ci))
        else:
            _count(skipped, "episode end without its start")
    if open_ep is not None:   # cut short (a crash): keep what was recorded
        f0, l0, c0, start = open_ep
        if start["method"] == DEMONSTRATION:
            spans.append((start["id"], start["workpiece"], f0, len(f_seq), l0, len(l_seq), c0, len(commands)))
    episodes = []
    for ep_id, workpiece, f0, f1, l0, l1, c0, c1 in spans:
        if f1 - f0 == 0:
            _count(skipped, "empty episodes")
            continue
        if l1 - l0 == 0:
            raise DatasetError(f"{path}: episode {ep_id!r} has no leader states on grind/{cell}/hw/leader/state")
        demonstrated = frozenset(seq for seq, demo in commands[c0:c1] if demo) if commands and c1 > c0 else None
        end_seq = max(demonstrated) if end_at_demonstration and demonstrated else None
        episodes.append(Episode(path, ep_id, workpiece, f_seq[f0:f1], f_z[f0:f1], l_seq[l0:l1], l_z[l0:l1],
                                demonstrated if demonstrated_only else None, end_seq))
    if not episodes:
        raise DatasetError(f"{path}: no demonstration episodes (method {DEMONSTRATION!r})"
                           + (f"; skipped: {skipped}" if skipped else ""))
    return Recording(path, sha256_file(path), episodes, skipped)


def episode_sequences(ep: Episode, decimation: int, phase: int) -> list[Sequence]:
    """Policy-rate sequences of one episode at one phase, split where the
    decimator resets (so each starts from a zero recurrent state). A step
    whose own or whose target's tick was not demonstrated has no target."""
    follower = decimate(ep.follower_seq, ep.follower_z, decimation, phase)
    leader = {s.seq: s for s in decimate(ep.leader_seq, ep.leader_z, decimation, phase)}
    out: list[Sequence] = []
    inputs: list[np.ndarray] = []
    targets: list[np.ndarray] = []

    def close() -> None:
        if inputs and np.isfinite(np.array(targets)).all(axis=1).sum() >= 2:
            out.append(Sequence(np.array(inputs), np.array(targets), ep.episode_id, phase))
        inputs.clear()
        targets.clear()

    missing = np.full(6, np.nan)
    for step in follower:
        if ep.end_seq is not None and step.seq + decimation > ep.end_seq:
            break     # the target would lie in the controller's retract
        if step.fresh:
            close()
        nxt = leader.get(step.seq + decimation)
        inputs.append(step.z)
        # a leader step that starts a new sequence averages across a gap: not a target
        ok = nxt is not None and not nxt.fresh
        if ok and ep.demonstrated is not None:
            ok = step.seq in ep.demonstrated and nxt.seq in ep.demonstrated
        targets.append(nxt.z if ok else missing)
    close()
    return out


def build_dataset(paths: list[Path], decimation: int = 50, phases: int = 1, val_fraction: float = 0.2,
                  seed: int = 0, residual: bool = True, cell: str | None = None,
                  demonstrated_only: bool = False, end_at_demonstration: bool = False) -> Dataset:
    recordings, not_demonstrations = [], []
    for p in paths:
        try:
            recordings.append(read_recording(p, cell, demonstrated_only, end_at_demonstration))
        except NoDemonstration as exc:
            not_demonstrations.append(str(exc))
    if not recordings:
        raise DatasetError("no demonstration episodes in the recordings: " + "; ".join(not_demonstrations[:5]))
    episodes = [ep for rec in recordings for ep in rec.episodes]
    keys = [f"{ep.source.name}#{ep.episode_id}" for ep in episodes]
    if len(set(keys)) != len(keys):
        # the same id twice in one file: make them distinct by position
        keys = [f"{k}@{i}" for i, k in enumerate(keys)]
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = 0 if len(episodes) < 2 else max(1, int(round(val_fraction * len(episodes))))
    val_idx = set(order[:n_val].tolist())
    phases = max(1, min(phases, decimation))
    phase_list = [round(k * decimation / phases) for k in range(phases)]
    train, val = [], []
    for i, ep in enumerate(episodes):
        if i in val_idx:
            val.extend(episode_sequences(ep, decimation, 0))
        else:
            for phase in phase_list:
                train.extend(episode_sequences(ep, decimation, phase))
    if not train:
        raise DatasetError(f"recordings {', '.join(str(p) for p in paths)}: too short for training "
                           f"(no episode gives two policy steps at decimation {decimation})")
    x = np.concatenate([s.inputs for s in train])
    y = np.concatenate([s.targets for s in train])
    ok = np.isfinite(y).all(axis=1)
    return Dataset(
        train=train, val=val, norm=Normalization.fit(x, y, residual),
        output_lo=y[ok].min(0), output_hi=y[ok].max(0),
        recordings=[{"path": str(r.path), "sha256": r.sha256, "episodes": len(r.episodes)} for r in recordings],
        decimation=decimation,
        train_episodes=[keys[i] for i in range(len(episodes)) if i not in val_idx],
        val_episodes=[keys[i] for i in sorted(val_idx)], skipped_files=not_demonstrations)
