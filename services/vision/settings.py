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
}
