"""`decompgrind bench vision`: one observation's compute (fusion and filtering).

Views are rendered once per workpiece by simhw's simulated sensor (default
tour, the default noise and dropouts, plus stray returns and a background
wall as a real structured-light sensor sees them); the timed part is what the
vision service does with them: frames, crop, voxel downsampling, outlier
removal, closing the base face. The quality of each cloud is its Chamfer
discrepancy to the true surface. ``--compare`` also times the other order
(downsampling first, then the outlier filter on the voxel means).

``registration`` (unless ``--no-registration``): the same tour with the
poses a real cell reports (simhw ``sensor.pose_errors``: the arm's
repeatability, a hand-eye offset, per-view jitter), on the uncut part, the
part cut to 0.4 mm above its target, and its target shape (every target
face cut, the least of the initial surface left to register to), observed
in that order as in one episode: the fused cloud's Chamfer to the true
surface with exact poses, with the errors unregistered, and registered
three ways (registration_figures), and how many views were accepted.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

WORKPIECES = ("WP-E1", "WP-E2", "WP-E3")


def views_with_clutter(wp, seed: int):
    """The default tour of the uncut workpiece, with 1 % stray returns near
    the part and a background wall behind it in every view."""
    from decompgrind.services.vision import fusion
    from decompgrind.services.vision.sources import RenderSource, capture_tour
    from decompgrind.shared import geometry
    rng = np.random.default_rng(seed)
    out = []
    for v in capture_tour(RenderSource(wp, [], seed=seed)):
        p = fusion.view_in_workpiece_frame(v)
        stray = p[rng.choice(len(p), max(1, len(p) // 100))] + rng.normal(0, 2.0, (max(1, len(p) // 100), 3))
        wall = np.column_stack([np.full(2000, -40.0), rng.uniform(-60, 60, (2000, 2))])
        world = geometry.transform_points(np.concatenate([stray, wall]), v.follower_pose)
        extra = geometry.inverse_transform_points(world, v.sensor_pose).astype(np.float32)
        out.append(v._replace(points=np.concatenate([v.points, extra])))
    return out


STATES = {"initial": None, "partly cut": 0.4, "cut": 0.0}   # target planes offset outwards by (mm); None: uncut


def registration_figures(log=print, seeds=(0, 1, 2)) -> dict:
    """Chamfer (mm^2) of the fused cloud to the true surface, per workpiece
    and state, mean over cell seeds (each a different hand-eye offset). One
    episode's observations in a row: the uncut part, the part with every
    target plane cut to 0.4 mm above the target, the target shape. Each
    fused with exact poses, with the pose errors unregistered, registered
    against the initial surface alone (``initial only``: what the first
    version did), registered with the sensor-pose correction that the
    episode's earlier observations learnt (``registered``: the default), and
    the same against the previous observation's fused cloud
    (``previous model``, ``registration.reference = "previous"``)."""
    import dataclasses
    from decompgrind.services.simhw.settings import DEFAULTS as SIM
    from decompgrind.services.vision import fusion, settings
    from decompgrind.services.vision.sources import RenderSource, capture_tour
    from decompgrind.shared import shape, workpiece
    out: dict = {}
    reg_cfg = fusion.RegistrationConfig.from_settings(settings.DEFAULTS["registration"])
    for name in WORKPIECES:
        wp = workpiece.load(name)
        cfg = fusion.FusionConfig.from_settings(settings.DEFAULTS, wp.bounds())
        initial = fusion.Reference.of_workpiece(wp)
        keys = ("exact", "errors", "initial_only", "registered", "previous_model")
        rows = {st: {k: [] for k in keys + ("accepted", "accepted_previous", "compute_s")} for st in STATES}
        for seed in seeds:
            sensor_cfg = {**SIM["sensor"], "pose_errors": {**SIM["sensor"]["pose_errors"], "cell_seed": seed}}
            carried = {"registered": fusion.SensorCorrection(), "previous_model": fusion.SensorCorrection()}
            previous = initial
            for state, offset in STATES.items():
                planes = np.asarray(wp.target_planes, dtype=float).copy()
                cuts = [] if offset is None else [(tuple(p[:3]), float(p[3]) + offset) for p in planes]
                truth = (wp.initial_surface(0.5) if offset is None else
                         dataclasses.replace(wp, target_planes=planes + [0, 0, 0, offset]).target_surface(0.5))
                exact = capture_tour(RenderSource(wp, cuts, seed=seed, sensor_cfg=sensor_cfg))
                noisy = capture_tour(RenderSource(wp, cuts, seed=seed, sensor_cfg=sensor_cfg, pose_errors=True))
                r = rows[state]
                r["exact"].append(shape.chamfer(fusion.fuse(exact, cfg).points, truth))
                r["errors"].append(shape.chamfer(fusion.fuse(noisy, cfg).points, truth))
                r["initial_only"].append(shape.chamfer(fusion.fuse(noisy, cfg, initial, reg_cfg).points, truth))
                f = fusion.fuse(noisy, cfg, initial, reg_cfg, carried["registered"])
                r["registered"].append(shape.chamfer(f.points, truth))
                r["accepted"].append(sum(x["accepted"] for x in f.registration))
                r["compute_s"].append(f.compute_s)
                carried["registered"] = f.correction
                g = fusion.fuse(noisy, cfg, previous, reg_cfg, carried["previous_model"])
                r["previous_model"].append(shape.chamfer(g.points, truth))
                r["accepted_previous"].append(sum(x["accepted"] for x in g.registration))
                carried["previous_model"] = g.correction
                previous = fusion.Reference.of_cloud(g.points, cfg.base_x_mm, cfg.voxel_mm)
        for state, r in rows.items():
            fig = {k: float(np.mean(v)) for k, v in r.items()}
            fig.update({f"{k}_all": [float(x) for x in v] for k, v in r.items() if k != "compute_s"})
            fig["views"] = len(exact)
            out[f"{name}/{state}"] = fig
            log(f"  registration {name} {state:10s}: Chamfer exact poses {fig['exact']:.4f}, pose errors "
                f"{fig['errors']:.4f}, initial only {fig['initial_only']:.4f}, registered {fig['registered']:.4f}, "
                f"previous model {fig['previous_model']:.4f} mm^2; {fig['accepted']:.1f}/{len(exact)} views accepted")
    return out


def run(repeats: int, compare: bool, log=print, registration: bool = True) -> dict:
    from decompgrind.services.vision import fusion, settings
    from decompgrind.shared import shape, workpiece
    orders = {"filter_then_downsample": True}
    if compare:
        orders["downsample_then_filter"] = False
    out = {}
    for label, first in orders.items():
        times, errors, counts = [], [], []
        for name in WORKPIECES:
            wp = workpiece.load(name)
            views = views_with_clutter(wp, seed=0)
            cfg = fusion.FusionConfig.from_settings(dict(settings.DEFAULTS, outliers_first=first), wp.bounds())
            fusion.fuse(views, cfg)   # warm-up
            for _ in range(repeats):
                f = fusion.fuse(views, cfg)
                times.append(f.compute_s)
            errors.append(shape.chamfer(f.points, wp.initial_surface(0.5)))
            counts.append(f.counts)
            log(f"  {label:24s} {name}: {np.median(times[-repeats:]):.3f} s, {f.counts['captured']} -> "
                f"{f.counts['closed']} points, Chamfer to the true surface {errors[-1]:.4f} mm^2")
        a = np.asarray(times)
        out[label] = {"observation_compute_s": {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
                                                "max": float(a.max()), "n": int(a.size)},
                      "chamfer_to_truth_mm2": {n: e for n, e in zip(WORKPIECES, errors)},
                      "counts": {n: c for n, c in zip(WORKPIECES, counts)}}
    result = dict(out["filter_then_downsample"])
    result["views"] = int(len(views))
    if compare:
        result["compare"] = {"downsample_then_filter": out["downsample_then_filter"]}
    if registration:
        result["registration"] = registration_figures(log)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind bench vision", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=10, help="timed fusions per workpiece")
    parser.add_argument("--compare", action="store_true", help="also time the other filter order")
    parser.add_argument("--no-registration", action="store_true", help="skip the pose-error and registration figures")
    args = parser.parse_args(argv)
    log = (lambda *_a, **_k: None) if args.json else print
    result = run(args.repeats, args.compare, log, registration=not args.no_registration)
    if args.json:
        print(json.dumps(result))
    else:
        c = result["observation_compute_s"]
        print(f"observation_compute_s ({result['views']} views): median {c['median']:.3f} s, p90 {c['p90']:.3f} s, "
              f"max {c['max']:.3f} s over {c['n']} (goal: median <= 1 s); Chamfer to the true surface "
              + ", ".join(f"{k} {v:.4f}" for k, v in result["chamfer_to_truth_mm2"].items()))
        if "compare" in result:
            o = result["compare"]["downsample_then_filter"]
            print(f"downsampling before the filter: median {o['observation_compute_s']['median']:.3f} s, Chamfer to the "
                  f"true surface " + ", ".join(f"{k} {v:.4f}" for k, v in o["chamfer_to_truth_mm2"].items()))
    return 0
