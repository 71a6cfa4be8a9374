"""The simulated cell, one tick at a time: the pure core of simhw.

``Cell.step(cmd_leader, cmd_follower)`` advances the leader and follower
arms, the belt contact, the material removal and the demonstrator by one
period and returns the messages of the new tick (leader state, follower
state, operator) as the graph's schemas want them. No I/O, no clock: the
service decides when to step (docs/architecture.md, "Clocks"). The cell is
a pure function of the workpiece, the seed and the command sequence.

Order within a tick (state k -> k+1): the forces of state k act during the
step (semi-implicit Euler), the belt removes what F_N(k) removes in dt (never
past the belt's new position), then the contact forces of state k+1 are
evaluated and published with it. Noise is drawn 16 normals per tick from one
stream (``NoiseStream``), whatever happens in the tick.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from decompgrind.shared.workpiece import Workpiece

from .demonstrator import Demonstrator, person_for
from .physics import Arm, Belt, Material, NoiseStream, belt_normal, belt_travel, coloured_gain
from .protective import Protection
from .sensor import Sensor
from .solid import Contact, VoxelSolid

DT = 1e-3
NOISE_PER_TICK = 17   # 12 state noise, 2 belt, 2 tremor, 1 perception
# a leading face this close (m) to the belt needs an up-to-date area profile
_PROFILE_MARGIN_M = 2e-3


class Command(NamedTuple):
    u0: float
    u1: float
    pose_target: tuple
    mode: str | None = None


def command_from_msg(msg: dict) -> Command:
    """A validated ArmCommand message -> Command."""
    u = msg["u"]
    return Command(u[0], u[1], tuple(msg["pose_target"]), msg.get("mode"))


class Cell:
    def __init__(self, cfg: dict, workpiece: Workpiece, seed: int = 0):
        self.cfg = cfg
        arms = cfg["arms"]
        self.leader = Arm(arms["leader_mass_kg"], arms["damping_ns_m"], arms["brake_m_s2"],
                          arms["rotation_rad_s"], arms["y_speed_m_s"])
        self.follower = Arm(arms["follower_mass_kg"], arms["damping_ns_m"], arms["brake_m_s2"],
                            arms["rotation_rad_s"], arms["y_speed_m_s"])
        self.demonstrator = Demonstrator(cfg["demonstrator"], DT)
        self.sensor = Sensor(cfg["sensor"])
        noise = cfg["noise"]
        self._sx, self._sdx, self._sf = noise["x_m"], noise["dx_m_s"], noise["f_n"]
        belt = cfg["belt"]
        self._belt_rel, self._belt_abs = belt["noise_rel"], belt["noise_n"]
        self._belt_a, self._belt_c = coloured_gain(belt["noise_rel_hz"], DT)
        self.protection = Protection(cfg["protective"])
        self.estopped = False
        self.reset(workpiece, seed)

    # -- lifecycle -----------------------------------------------------------
    def reset(self, workpiece: Workpiece, seed: int) -> None:
        """Load a fresh solid, put both arms at rest at the safe pose, reseed,
        clear protective stops; tick 0 at t = 0. An e-stop stays latched: only
        the operator's release clears it. A workpiece the solid cannot be
        built from raises ValueError and changes nothing."""
        sc = self.cfg["solid"]
        solid = VoxelSolid(workpiece, sc["voxel_mm"], sc["bin_mm"], sc["max_voxels"],
                           contact=Contact.from_belt(self.cfg["belt"]))
        material = Material(self.cfg["material"], self.cfg["belt"], workpiece.density)
        # each episode starts on a belt as worn as the settings say (a run stays
        # a function of its seed); change_belt() gives a new one mid-episode
        self.belt = Belt(self.cfg["belt"])
        self.workpiece, self.solid, self.material = workpiece, solid, material
        self.seed = int(seed)
        self.k_e, self.c_e = self.material.stiffness, self.material.damping
        self._depth_rate = 0.0
        self.noise = NoiseStream([self.seed, 0], NOISE_PER_TICK)
        self.captures = 0
        pose = self.safe_pose()
        self.follower.place(pose)
        self.leader.place(pose)
        self.demonstrator.reset(person_for(self.cfg["demonstrator"], self.seed))
        self.protection.clear()
        self.follower.braked = self.leader.braked = self.estopped
        self.k = 0
        self.t_offset = 0.0
        self.belt_noise = 0.0
        self.solid.set_normal(belt_normal(self.follower.q), belt_travel(self.follower.q))
        self._profile_q = self.follower.q
        self.fn = self.ft = 0.0
        self.hand = (0.0, 0.0)
        self.operator_active = False
        self._update_contact(0.0)
        self._emit()

    def safe_pose(self) -> list[float]:
        """Standard orientation (P's +X toward the belt), the workpiece's
        bounding sphere ``safe_clearance_mm`` away from the belt."""
        clearance = self.cfg["arms"]["safe_clearance_mm"]
        return [-(self.solid.reach_mm + clearance) * 1e-3, 0.0, 0.0, 0.0, 0.0, 0.0]

    @property
    def t(self) -> float:
        return self.k * DT + self.t_offset

    def advance_clock(self, seconds: float) -> None:
        """Charge cell time without stepping (a lockstep sensor capture); the
        waiting tick's states carry the charged time."""
        self.t_offset += seconds
        for msg in self.states:
            msg["t"] = self.t

    def change_belt(self) -> None:
        """Put a new belt on: the removal rate is a fresh belt's again."""
        self.belt.change()

    def estop(self) -> None:
        """Brake both arms and keep them braked until the operator's release."""
        self.estopped = True
        self.leader.braked = self.follower.braked = True

    def release_estop(self) -> None:
        """The operator's release: the arms may move from the next step; the
        waiting tick's states say so (a lockstep job starts from them)."""
        self.estopped = False
        for name, arm, msg in zip(("leader", "follower"), (self.leader, self.follower), self.states):
            arm.braked = name in self.protection.reasons
            msg["stopped"] = arm.braked

    # -- one tick ------------------------------------------------------------
    def step(self, cmd_leader: Command | None, cmd_follower: Command | None):
        """Advance one period. A None command (none yet, stale, or e-stop)
        brakes that arm: it decelerates to rest and holds, ``stopped``."""
        i = self.noise.take()
        buf = self.noise.buf
        protection = self.protection
        cmd_leader, cmd_follower = protection.gate(cmd_leader, cmd_follower)
        leader, follower = self.leader, self.follower
        leader.braked = self.estopped or cmd_leader is None
        follower.braked = self.estopped or cmd_follower is None

        active = cmd_leader is not None and cmd_leader.mode == "demonstrate" and not self.estopped
        self.hand = self.demonstrator.hand_force(active, self._felt_ft, leader.x1, leader.v0, leader.v1,
                                                 buf[i + 14], buf[i + 15], buf[i + 16])
        self.operator_active = active

        if cmd_follower is None:
            follower.step(0.0, 0.0, -self.fn, self.ft, DT)
        else:
            follower.step(cmd_follower.u0, cmd_follower.u1, -self.fn, self.ft, DT)
            follower.track(cmd_follower.pose_target, DT)
        if cmd_leader is None:
            leader.step(0.0, 0.0, self.hand[0], self.hand[1], DT)
        else:
            leader.step(cmd_leader.u0, cmd_leader.u1, self.hand[0], self.hand[1], DT)
            leader.track(cmd_leader.pose_target, DT)

        face = self.solid.s
        if self.fn > 0.0:
            self.belt.wear(self.solid.remove(self.material.removal_rate(self.fn) * self.belt.grit() * DT,
                                             -1000.0 * follower.x0))
        # penetration rate: the arm's motion plus the face receding
        self._depth_rate = follower.v0 + (self.solid.s - face) * (1e-3 / DT) if self.fn > 0.0 else follower.v0
        self.belt_noise = self._belt_a * self.belt_noise + self._belt_c * buf[i + 12]
        self._update_contact(buf[i + 13])
        self.k += 1
        protection.check("leader", leader, self.hand)
        protection.check("follower", follower, (self.fn, self.ft))
        states = self._emit(i)
        if protection.reasons:
            protection.annotate(states)
        return states

    def _update_contact(self, w_abs: float) -> None:
        follower = self.follower
        # the arm replaces q whenever it turns: identity says "same orientation"
        if self._profile_q is not follower.q:
            if follower.x0 + self.solid.reach_mm * 1e-3 < -_PROFILE_MARGIN_M:
                self.fn = self.ft = 0.0     # out of reach in any orientation
                return
            self.solid.set_normal(belt_normal(follower.q), belt_travel(follower.q))
            self._profile_q = follower.q
        depth = follower.x0 + self.solid.s * 1e-3
        if depth <= 0.0:
            self.fn = self.ft = 0.0
            return
        fn = self.k_e * depth + self.c_e * self._depth_rate
        if fn <= 0.0:
            self.fn = self.ft = 0.0
            return
        area = self.solid.area()
        self.fn = fn
        self.ft = self.material.ratio(area) * fn * (1.0 + self._belt_rel * self.belt_noise) + self._belt_abs * w_abs

    # -- messages --------------------------------------------------------------
    def _emit(self, i: int | None = None):
        if i is None:
            i = self.noise.take()
        buf = self.noise.buf
        t, k = self.t, self.k
        sx, sdx, sf = self._sx, self._sdx, self._sf
        f, l = self.follower, self.leader
        ffx, ffz = -self.fn + sf * buf[i + 4], self.ft + sf * buf[i + 5]
        lfz = self.hand[1] + sf * buf[i + 11]
        # what the hand feels: the handle's pull (the leader's sensor), or ideally the follower's
        self._felt_ft = -lfz if self.demonstrator.feel_leader else ffz
        self.states = (
            {"t": t, "seq": k, "x": [l.x0 + sx * buf[i + 6], l.x1 + sx * buf[i + 7]],
             "dx": [l.v0 + sdx * buf[i + 8], l.v1 + sdx * buf[i + 9]],
             "f": [self.hand[0] + sf * buf[i + 10], lfz],
             "pose": l.pose(), "stopped": l.braked},
            {"t": t, "seq": k, "x": [f.x0 + sx * buf[i], f.x1 + sx * buf[i + 1]],
             "dx": [f.v0 + sdx * buf[i + 2], f.v1 + sdx * buf[i + 3]],
             "f": [ffx, ffz], "pose": f.pose(), "stopped": f.braked},
            {"t": t, "seq": k, "f": [self.hand[0], self.hand[1]], "active": self.operator_active},
        )
        return self.states

    # -- sensor ----------------------------------------------------------------
    def capture_job(self, view: int) -> "CaptureJob":
        """Snapshot what one sensor view needs (solid, pose, its own noise
        stream) so that the rendering can run outside the cell's lock."""
        rng = np.random.default_rng([self.seed, 1, self.captures])
        self.captures += 1
        return CaptureJob(self.sensor, self.workpiece, self.solid.current_cuts(), self.follower.pose(),
                          rng, self.t, int(view))

    def capture(self, view: int) -> dict:
        """One sensor view now; the reply of hw/sensor/capture (the caller
        charges ``dwell_s``)."""
        return self.capture_job(view).run()

    def status(self) -> dict:
        s = self.solid
        return {"tick": self.k, "sim_time_s": self.t, "workpiece": self.workpiece.name, "seed": self.seed,
                "contact": self.fn > 0.0, "fn": self.fn, "ft": self.ft,
                "area_mm2": s.area() if s.normal is not None and self.fn > 0.0 else 0.0,
                "face_mm": s.s if math.isfinite(s.s) else None,
                "removed_mm3": s.removed_volume(), "swept_mm3": s.swept_volume,
                "belt_used_mm3": self.belt.used, "belt_grit": self.belt.grit(),
                "estop": self.estopped, "leader_stopped": self.leader.braked,
                "follower_stopped": self.follower.braked, "demonstrating": self.operator_active,
                **self.protection.status()}


class CaptureJob:
    __slots__ = ("sensor", "workpiece", "cuts", "pose", "rng", "t", "view", "dwell_s")

    def __init__(self, sensor: Sensor, workpiece: Workpiece, cuts, pose, rng, t: float, view: int):
        self.sensor, self.workpiece, self.cuts, self.pose = sensor, workpiece, cuts, pose
        self.rng, self.t, self.view, self.dwell_s = rng, t, view, sensor.dwell_s

    def run(self) -> dict:
        points = self.sensor.capture(self.workpiece, self.cuts, self.pose, self.rng)
        # rendered at the true poses, reported with a real cell's pose errors
        sensor_pose, follower_pose = self.sensor.errors.report(self.sensor.pose, self.pose, self.rng)
        return {"t": self.t, "view": self.view, "points": points, "sensor_pose": sensor_pose,
                "follower_pose": follower_pose, "dwell_s": self.dwell_s}
