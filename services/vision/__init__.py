"""vision: multi-view point cloud in the workpiece frame P, filtered."""
