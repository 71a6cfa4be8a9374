"""Workpiece files: the shipped set, strict validation, the WP-E designs'
contact areas, and mesh workpieces through the solid and the sensor."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decompgrind.services.simhw.sensor import Sensor, default_viewpoints
from decompgrind.services.simhw.settings import DEFAULTS
from decompgrind.services.simhw.solid import VoxelSolid
from decompgrind.shared import geometry
from decompgrind.shared import workpiece as workpieces

PAPER = {  # name: (density, diameter, height), Tables teach_shape and simpleshape
    "WP-T1": (0.30, 10, 20), "WP-T2": (0.60, 25, 2),
    "WP-S1": (0.30, 10, 20), "WP-S2": (0.30, 14, 15), "WP-S3": (0.45, 17, 15),
    "WP-S4": (0.45, 21, 10), "WP-S5": (0.60, 25, 10),
}


def test_the_shipped_set_loads_and_matches_the_paper():
    names = workpieces.shipped()
    assert set(PAPER) | {"WP-E1", "WP-E2", "WP-E3"} <= set(names)
    for name, (density, d, h) in PAPER.items():
        wp = workpieces.load(name)
        assert (wp.shape, wp.density, wp.diameter_mm, wp.height_mm) == ("cylinder", density, d, h)
        assert 0 < wp.volume(target=True) < wp.volume()
    assert [workpieces.load(f"WP-E{i}").density for i in (1, 2, 3)] == [0.30, 0.45, 0.60]


def cut_areas(name):
    wp = workpieces.load(name)
    out = []
    for nd in wp.target_planes:
        solid = VoxelSolid(wp, 0.25, 0.05)
        solid.set_normal(nd[:3])
        out.append(solid.area(nd[3] + 1e-6))
    return out


def test_the_wp_e_cut_areas_span_the_training_parts():
    t1, t2 = math.pi * 25.0, math.pi * 156.25       # WP-T1 and WP-T2 faces
    e1, e2, e3 = cut_areas("WP-E1"), cut_areas("WP-E2"), cut_areas("WP-E3")
    assert max(e1) == pytest.approx(484.0, rel=0.02) and min(e1) > 0.8 * t2   # large
    assert max(e2) == pytest.approx(t2, rel=0.02) and min(e2) > 2 * t1        # medium to large
    assert max(e3) < 1.3 * t1                                               # small


BAD = {
    "not toml": ("name = ", "not valid TOML"),
    "no density": ('name = "x"\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[1, 0, 0, 0.5]]', "density: missing"),
    "density too high": ('name = "x"\ndensity = 1.5\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[1, 0, 0, 0.5]]', "density: 1.5 outside"),
    "unknown top field": ('name = "x"\ndensity = 0.3\ncolour = "red"\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[1, 0, 0, 0.5]]', "colour: unknown field"),
    "bad shape": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "sphere"\n[target]\nplanes = [[1, 0, 0, 0.5]]', "initial.shape"),
    "negative diameter": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "cylinder"\ndiameter_mm = -3\nheight_mm = 5\n[target]\nplanes = [[1, 0, 0, 0.5]]', "initial.diameter_mm"),
    "field of another shape": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\ndiameter_mm = 3\n[target]\nplanes = [[1, 0, 0, 0.5]]', "initial.diameter_mm: unknown field"),
    "zero normal": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[0, 0, 0, 0.5]]', "target.planes[0]: normal is zero"),
    "short plane": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[1, 0, 0]]', "target.planes[0]"),
    "target outside": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]\n[target]\nplanes = [[1, 0, 0, -5]]', "does not intersect"),
    "missing mesh": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "mesh"\npath = "nope.stl"\n[target]\nplanes = [[1, 0, 0, 0.5]]', "initial.path"),
    "no target": ('name = "x"\ndensity = 0.3\n[initial]\nshape = "box"\nsize_mm = [1, 1, 1]', "target: missing"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_file_names_the_file_and_the_field(tmp_path, case):
    text, expected = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(workpieces.WorkpieceError) as err:
        workpieces.load(path)
    assert str(path) in str(err.value) and expected in str(err.value)


def test_an_unknown_name_lists_the_shipped_ones():
    with pytest.raises(workpieces.WorkpieceError, match="WP-E1"):
        workpieces.load("WP-NOPE")


def test_a_mesh_workpiece_goes_through_the_solid_and_the_sensor(tmp_path):
    import open3d as o3d
    box = o3d.geometry.TriangleMesh.create_box(12.0, 10.0, 8.0)
    box.translate((0.0, -5.0, -4.0))
    o3d.io.write_triangle_mesh(str(tmp_path / "part.stl"), box.compute_triangle_normals())
    (tmp_path / "part.toml").write_text('name = "mesh-box"\ndensity = 0.3\n[initial]\nshape = "mesh"\n'
                                        'path = "part.stl"\n[target]\nplanes = [[1, 0, 0, 10.0]]\n')
    wp = workpieces.load(tmp_path / "part.toml")
    assert wp.height_mm == pytest.approx(12.0)
    solid = VoxelSolid(wp, 0.5, 0.05)
    solid.set_normal((1.0, 0.0, 0.0))
    assert solid.area(6.0) == pytest.approx(80.0, rel=0.02)
    assert solid.volume() == pytest.approx(960.0, rel=0.02)
    cfg = {**DEFAULTS["sensor"], "noise_mm": 0.0, "dropout": 0.0}
    sensor = Sensor(cfg)
    cuts = [((1.0, 0.0, 0.0), 10.0)]
    pose = default_viewpoints(3)[1]
    pts = sensor.capture(wp, cuts, pose, np.random.default_rng(0)).astype(np.float64)
    p = geometry.inverse_transform_points(pts @ sensor.rotation.T + sensor.position_mm, np.asarray(pose))
    assert len(p) > 500
    lo, hi = np.array([0.0, -5.0, -4.0]), np.array([10.0, 5.0, 4.0])
    distance = np.max(np.concatenate([lo - p, p - hi], axis=1), axis=1)
    assert np.abs(distance).max() < 1e-3          # on the cut box's surface
    assert (np.abs(p[:, 0] - 10.0) < 1e-3).sum() > 100   # the cut face is seen
