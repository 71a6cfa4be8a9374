"""Pictures of the shipped workpieces for docs/workpieces.md.

    python -m decompgrind.services.simhw.pictures [OUT_DIR]   (default docs/img)

For every shipped workpiece: <name>-initial.png (the initial shape) and
<name>-target.png (the target's surface in blue, the initial surface that
grinding removes in light orange, as the paper's pictures set the two
apart). Drawn with matplotlib (Agg, no display) from the surface samples of
shared/workpiece.py, P's +X (the free end) up.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from decompgrind.shared import workpiece as workpieces
from decompgrind.shared.settings import REPO_ROOT

GREY, BLUE, REMOVED = "#6f6f6f", "#1f5fbf", "#e0a060"


def _axes(fig, wp):
    ax = fig.add_subplot(projection="3d")
    lo, hi = wp.bounds()
    half = float(np.max(hi - lo)) / 2
    centre = (lo + hi) / 2
    # plot (y, z, x): the part's height (P's x) is the vertical axis
    ax.set_xlim(centre[1] - half, centre[1] + half)
    ax.set_ylim(centre[2] - half, centre[2] + half)
    ax.set_zlim(centre[0] - half, centre[0] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-55)
    ax.set_xlabel("y mm", fontsize=7)
    ax.set_ylabel("z mm", fontsize=7)
    ax.set_zlabel("x mm", fontsize=7)
    ax.tick_params(labelsize=6, pad=0)
    from matplotlib.ticker import MaxNLocator
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    return ax


def _scatter(ax, pts, color, size, alpha):
    ax.scatter(pts[:, 1], pts[:, 2], pts[:, 0], s=size, c=color, alpha=alpha, linewidths=0, depthshade=True)


def render(wp: workpieces.Workpiece, out_dir: Path, spacing_mm: float | None = None) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    if spacing_mm is None:    # about the same number of points whatever the size
        lo, hi = wp.bounds()
        spacing_mm = max(0.25, float(np.max(hi - lo)) / 45)
    initial = wp.initial_surface(spacing_mm)
    target = wp.target_surface(spacing_mm)
    for kind in ("initial", "target"):
        fig = plt.figure(figsize=(3.0, 3.0), dpi=110)
        ax = _axes(fig, wp)
        if kind == "initial":
            _scatter(ax, initial, GREY, 1.2, 0.9)
        else:
            removed = initial[~wp.inside_target(initial, tol=1e-6)]
            _scatter(ax, removed, REMOVED, 1.0, 0.9)
            _scatter(ax, target, BLUE, 1.2, 0.9)
        ax.set_title(f"{wp.name} {kind} ({wp.density:.0%})", fontsize=8)
        fig.tight_layout()
        path = out_dir / f"{wp.name}-{kind}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else REPO_ROOT / "docs" / "img"
    for name in workpieces.shipped():
        for path in render(workpieces.load(name), out):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
