"""vision settings: the viewpoint tour, the sensor source and the filters."""
DEFAULTS = {
    "source": "sim",            # sim: hw/sensor/capture over Zenoh | files: a folder of captures
    "files_dir": "",            # source = files: folder with poses.json and one PLY/PCD per view
    "views": 0,                 # views per observation (0: the source's default tour)
    # Follower poses [X, Y, Z (m), rx, ry, rz] of the tour; empty: the simulated
    # cell's default tour (services/simhw/sensor.py default_viewpoints).
    "viewpoints": [],
    "move_timeout_s": 120.0,    # wall seconds for one ctl/move
    "capture_timeout_s": 60.0,  # wall seconds for one hw/sensor/capture
    # Workpiece whose initial bounds crop the cloud (a request's "workpiece"
    # overrides it); empty: crop to crop_box_mm.
    "workpiece": "",
    "crop_margin_mm": 1.0,
    "crop_box_mm": [[-1.0, -60.0, -60.0], [120.0, 60.0, 60.0]],   # P frame, when no workpiece is known
    "voxel_mm": 0.5,            # voxel downsampling edge
    # open3d's threads (0: its default, every core). Its ICP sums in parallel
    # in an order that changes from call to call, so with more than one the
    # registration differs in the last bits and, through the carried
    # correction and the accept checks, a loop episode is no longer a
    # function of its seed (docs/engine.md, "Determinism").
    "threads": 1,
    "outliers": "statistical",  # statistical | radius | none
    "outlier_neighbors": 16,    # statistical: neighbours; radius: minimum points within outlier_radius_mm
    "outlier_std": 2.5,         # statistical: keep points within mean + this * std of the neighbour distance
    "outlier_radius_mm": 1.5,   # radius filter
    "outliers_first": True,     # filter the raw points, then downsample (false: the other way round; docs/vision.md)
    # The held base face (x = base_x_mm in P) is behind the tool flange and never
    # seen: close the cloud there with samples of its cross-section, so that the
    # cloud describes the whole solid (the shape error compares whole surfaces).
    "close_base": True,
    "base_x_mm": 0.0,
    # Each view registered to the workpiece's initial surface before fusing
    # (point-to-plane ICP, Tukey kernel; docs/vision.md): a real cell's poses are
    # off by the arm's repeatability, the hand-eye calibration and jitter.
    # Needs a known workpiece. A registration that fails the checks is rejected
    # (the view keeps its reported pose, or is left out with drop_rejected).
    "registration": {
        "enabled": True,
        "max_mm": 1.0,          # correspondence distance
        "tukey_mm": 0.3,        # robust kernel: cut faces deeper than this hardly pull
        "max_points": 3000,     # each view thinned to about this many points for the ICP
        "iterations": 30,
        "min_fitness": 0.3,     # fraction of the view's points within max_mm of the model
        "max_rmse_mm": 0.3,
        "max_shift_mm": 1.5,    # a larger correction is not a calibrated cell's error
        "max_turn_deg": 0.5,    # the cell's errors are about 0.05 deg per axis
        "drop_rejected": False,
        # > 0: view points whose normal differs more from the model's (cut faces)
        # take no part; off: on the uncut parts it drops the edges that hold a
        # view in place and lets it turn (docs/vision.md)
        "max_normal_deg": 0.0,
        "rounds": 2,            # segment against the model and ICP, twice
        "correction_min_views": 2,   # accepted views that re-estimate the sensor pose's correction
        # The model of an episode's later observations: "initial" (the uncut
        # surface; with the pose correction learnt where it still fits) or
        # "previous" (the last fused cloud: follows the cuts, but a shallow cut
        # parallel to a face since then drags the views; docs/vision.md).
        "reference": "initial",
    },
}
