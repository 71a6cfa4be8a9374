"""gcsp settings: the MPC (csp) with cost (cost), its search and its limits."""
DEFAULTS = {
    "device": "auto",              # auto (cuda when available) | cpu | cuda
    "threads": 1,                  # torch CPU threads while planning (0: torch's default; docs/gcsp.md)
    "horizon": 2,                  # H: cuts planned per update
    "k_c": 1.0e-4,                 # removal-cost constant in eta = k_c V / h (V mm^3, h mm; docs/gcsp.md)
    # candidate limits: the belt and the follower's reach. n = (cos psi cos theta,
    # cos psi sin theta, sin psi) in P; |angles| <= 90 deg keeps n.x >= 0, i.e. the
    # held base never faces the belt.
    "theta_range_deg": [-90.0, 90.0],
    "psi_range_deg": [-90.0, 90.0],
    "target_tolerance_mm": 0.02,   # a cut may reach at most this far into the target
    "fit_tolerance_mm": 1.0,       # target points may stick out of the cloud's bounds this much
    # a part already ground (plan request's overcut_ok) may lie below the
    # target up to this: an overshooting segment; more is a wrong target or frame
    "overcut_max_mm": 5.0,
    # geometry of the model (docs/gcsp.md)
    "max_cloud_points": 2500,      # the cloud is thinned to this for planning
    "max_target_points": 2000,
    "grid_cells": 40000,           # cells of the hull-distance and target-nearest grids
    "volume_samples": 6000,        # interior samples for the removed volume
    "face_samples": 20,            # cut-face grid points per side
    "knn": 8,                      # cloud neighbours kept per target point
    # search (docs/gcsp.md)
    "directions": 64,              # Fibonacci directions (hemisphere) added to the target's face normals
    "candidates": 10,              # best single cuts kept (after suppressing near duplicates)
    "first_candidates": 6,         # of which the best are tried first; later cuts: those and the target's faces
    "suppress_deg": 8.0,           # near-duplicate angle for that suppression
    "refine_starts": 1,            # best sequences refined locally
    "refine_population": 32,
    "refine_iterations": 2,
    "refine_sigma": [2.0, 2.0, 0.2],   # initial spread: theta (deg), psi (deg), depth (mm)
    "refine_margin": 0.01,         # a refined sequence must be this much (relative) better to be taken (docs/gcsp.md)
    "batch": 512,                  # sequences scored per batch
    # A replica of a planner pool shared by several cells (services/gcsp/pool.py):
    # serves gcsp/plan of `cells` ("*": every cell) only while it is idle.
    "pool": False,
    "cells": "*",
}
