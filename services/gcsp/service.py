"""`decompgrind run gcsp`: the cutting-surface MPC as a queryable.

gcsp/plan {cloud (N, 3), target (M, 3), horizon?, seed?, target_planes?}
  -> {planes (H, 3) [theta, psi, x], chamfer[H], removal[H] (k_c V/h),
      predicted_error, plan_s, ...}; the reply is also published on
      gcsp/planned for the recording.

Bad input (empty or NaN clouds are refused by the schema; a target that does
not fit inside the workpiece, a flat cloud, ...) gets an error reply that
says why, and the service keeps serving. Planning runs on the query's
thread, one plan at a time (a second query waits for the first).
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from decompgrind.shared.runtime import Node, ReplyError

from . import planner, pool

log = logging.getLogger("decompgrind.gcsp")


def reply_message(p: planner.Plan) -> dict:
    """The PlanReply map for a plan (schema fields plus what the sequencer uses:
    lead_mm for Gamma_sur^-1 and the removed volume to skip empty cuts)."""
    return {
        "planes": np.ascontiguousarray(p.planes, dtype=np.float64),
        "chamfer": [float(v) for v in p.chamfer],
        "removal": [float(v) for v in p.removal],
        "predicted_error": float(p.predicted_error),
        "plan_s": float(p.plan_s),
        "cost": float(p.extra.get("exact_cost", p.cost)),
        "model_cost": float(p.cost),
        "initial_error": float(p.initial_error),
        "overcut_mm": float(p.extra.get("overcut_mm", 0.0)),
        "volume_mm3": [float(v) for v in p.volume],
        "height_mm": [float(v) for v in p.height],
        "lead_mm": [float(v) for v in p.lead],
        "evaluations": int(p.evaluations),
        "device": p.device,
    }


class PlanServer:
    """gcsp/plan's handler: one plan at a time, counted; the reply is also
    published on gcsp/planned (``publish``). The bus and the in-process
    engine (services/engine) both serve it."""

    def __init__(self, cfg: dict, publish):
        self.cfg = cfg
        self.device = planner.pick_device(cfg["device"])
        self.publish = publish
        self.lock = threading.Lock()
        self.stats = {"plans": 0, "failed": 0, "overcut": 0, "last_plan_s": None, "device": str(self.device)}

    def on_plan(self, req: dict) -> dict:
        cfg, stats = self.cfg, self.stats
        horizon = req.get("horizon") or cfg["horizon"]
        with self.lock:
            try:
                p = planner.plan_update(req["cloud"], req["target"], cfg, horizon=horizon,
                                        seed=int(req.get("seed") or 0), target_planes=req.get("target_planes"),
                                        overcut_ok=bool(req.get("overcut_ok", False)))
            except planner.PlanError as exc:
                stats["failed"] += 1
                raise ReplyError(f"gcsp/plan: {exc}") from None
        stats["plans"] += 1
        stats["last_plan_s"] = p.plan_s
        msg = reply_message(p)
        if msg["overcut_mm"]:
            stats["overcut"] += 1
            log.warning("the part is cut up to %.2f mm below the target: planning for what is left above it",
                        msg["overcut_mm"])
        self.publish(msg)
        log.info("planned H=%d in %.3f s: first plane %s, predicted error %.4f mm^2",
                 len(p.planes), p.plan_s, np.round(p.planes[0], 4).tolist(), p.predicted_error)
        return msg


def run(node: Node) -> None:
    cfg = node.cfg
    # gcsp.pool: one replica of a pool serving gcsp.cells (services/gcsp/pool.py)
    replica = None
    planned = None if cfg["pool"] else node.publisher("gcsp/planned")

    def publish(msg: dict) -> None:
        if replica is not None:
            replica.publish("gcsp/planned", msg)      # on the cell that asked
        else:
            planned.put(msg)

    server = PlanServer(cfg, publish)
    if cfg["pool"]:
        replica = pool.Replica(node, "gcsp/plan", server.on_plan, cfg["cells"])
    else:
        node.serve("gcsp/plan", server.on_plan)
    node.status_extra = lambda: {**server.stats, **(replica.status() if replica else {})}
    node.announce()
    if replica:
        replica.announce()
    node.wait()
    if replica:
        replica.close()
