"""The paper's figures from stored runs (matplotlib, PNG, no display)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

LABELS = {"proposed": "Proposed", "rand-hyb": "Rand-Hyb", "csp-hyb": "CSP-Hyb", "bcil": "BCIL",
          "bcil-all": "BCIL-all", "demo-speed-1": "Demo-Speed-1", "demo-speed-2": "Demo-Speed-2",
          "proposed-wpe": "Training WP-E"}
COLOURS = {"proposed": "tab:red", "rand-hyb": "tab:gray", "csp-hyb": "tab:blue", "bcil": "tab:green",
           "bcil-all": "tab:olive", "demo-speed-1": "tab:purple", "demo-speed-2": "tab:orange",
           "proposed-wpe": "tab:brown"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def for_study(study, runs: list[dict], out: Path, runs_dir: Path) -> list[Path]:
    if not runs:                # nothing stored yet (--tables-only on a fresh folder): no figure to draw
        return []
    out.mkdir(parents=True, exist_ok=True)
    made = []
    if study.name == "rq1":
        made += [shape_error_bars(study, runs, out / "fig_shape_error.png"),
                 result_shape(study, runs, out / "fig_result_shape.png"),
                 final_shapes(study, runs, runs_dir, out / "table_result_shape.png")]
    elif study.name == "rq2":
        made.append(force_figure(study, runs, runs_dir, out / "fig_force.png"))
    elif study.name in ("rq3", "rq4"):
        made.append(result_shape(study, runs, out / f"fig_{study.name}_error_vs_time.png"))
    return [p for p in made if p is not None]


def shape_error_bars(study, runs, path: Path) -> Path:
    """Fig. shape_error: final shape error per method and workpiece (mean +- std)."""
    plt = _plt()
    ms = [m for m in study.methods if any(r["method"] == m for r in runs)]
    ws = list(study.workpieces)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / max(1, len(ms))
    for i, m in enumerate(ms):
        means, stds = [], []
        for w in ws:
            e = [r["final_error"] for r in runs if r["method"] == m and r["workpiece"] == w
                 and r.get("final_error") is not None]
            means.append(np.mean(e) if e else np.nan)
            stds.append(np.std(e) if e else 0.0)
        ax.bar(np.arange(len(ws)) + (i - (len(ms) - 1) / 2) * width, means, width, yerr=stds, capsize=2,
               label=LABELS.get(m, m), color=COLOURS.get(m))
    initial = [np.mean([r["initial_error"] for r in runs if r["workpiece"] == w and r.get("initial_error")])
               for w in ws]
    ax.scatter(np.arange(len(ws)), initial, marker="_", s=400, color="k", label="initial", zorder=3)
    ax.set_xticks(np.arange(len(ws)), ws)
    ax.set_ylabel("final shape error (mm$^2$)")
    ax.set_yscale("log")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def result_shape(study, runs, path: Path) -> Path:
    """Fig. result_shape: shape error against execution time, one panel per
    workpiece, every repetition of every method."""
    plt = _plt()
    ws = list(study.workpieces)
    fig, axes = plt.subplots(1, len(ws), figsize=(4 * len(ws), 3.2), squeeze=False)
    for ax, w in zip(axes[0], ws):
        for m in study.methods:
            first = True
            for r in runs:
                if r["method"] != m or r["workpiece"] != w or not r.get("curve"):
                    continue
                c = np.asarray(r["curve"], dtype=float)
                ax.plot(c[:, 0], c[:, 1], "-o", ms=2.5, lw=1, color=COLOURS.get(m),
                        label=LABELS.get(m, m) if first else None, alpha=0.8)
                first = False
        ax.set_title(w)
        ax.set_xlabel("execution time (s)")
        ax.set_yscale("log")
    axes[0][0].set_ylabel("shape error (mm$^2$)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def rep0_file(runs_dir: Path, method: str, workpiece: str, kind: str) -> Path:
    """Repetition 0's array file of a cell; for a learned method, that of
    its first policy (the lowest training seed)."""
    plain = runs_dir / f"{method}__{workpiece}__s0.{kind}.npy"
    seeded = sorted(runs_dir.glob(f"{method}__{workpiece}__s0__t*.{kind}.npy"),
                    key=lambda p: int(p.name.split("__t")[1].split(".")[0]))
    return plain if plain.exists() or not seeded else seeded[0]


def final_shapes(study, runs, runs_dir: Path, path: Path) -> Path | None:
    """Table result_shape: the final observed cloud of repetition 0 per method
    and workpiece, coloured by height (x) and seen from the side."""
    plt = _plt()
    ms = [m for m in study.methods if any(r["method"] == m for r in runs)]
    ws = list(study.workpieces)
    if not ms:
        return None
    fig = plt.figure(figsize=(2.4 * len(ws), 2.3 * len(ms)))
    for i, m in enumerate(ms):
        for j, w in enumerate(ws):
            ax = fig.add_subplot(len(ms), len(ws), i * len(ws) + j + 1, projection="3d")
            cloud_file = rep0_file(runs_dir, m, w, "cloud")
            if cloud_file.exists():
                p = np.load(cloud_file)
                ax.scatter(p[:, 1], p[:, 2], p[:, 0], c=p[:, 0], s=0.5, cmap="viridis")
                lim = float(np.abs(p[:, 1:]).max()) if len(p) else 1.0
                ax.set_xlim(-lim, lim)
                ax.set_ylim(-lim, lim)
                ax.set_zlim(0, max(1.0, float(p[:, 0].max())))
            ax.view_init(elev=20, azim=35)
            ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
            if i == 0:
                ax.set_title(w, fontsize=9)
            if j == 0:
                ax.text2D(-0.15, 0.5, LABELS.get(m, m), transform=ax.transAxes, rotation=90, va="center", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _smooth(v: np.ndarray, k: int = 25) -> np.ndarray:
    """A k-sample moving average (same length)."""
    return np.convolve(v, np.ones(k) / k, mode="same")


def force_figure(study, runs, runs_dir: Path, path: Path, target_ft: float = 4.0, t_from: float = 3.0) -> Path | None:
    """Fig. force: (a) tangential force error against the 4 N target and (b)
    normal force, t >= 3 s after the first contact, per WP-S and method
    (repetition 0; a 0.25 s moving average of the 100 Hz samples)."""
    plt = _plt()
    ws = list(study.workpieces)
    fig, axes = plt.subplots(2, len(ws), figsize=(3.2 * len(ws), 5), squeeze=False, sharey="row")
    any_data = False
    for j, w in enumerate(ws):
        for m in study.methods:
            f_file = rep0_file(runs_dir, m, w, "forces")
            if not f_file.exists():
                continue
            d = np.load(f_file).astype(float)
            contact = np.nonzero(d[:, 1] > 0.3)[0]
            if not len(contact):
                continue
            t = d[:, 0] - d[contact[0], 0]
            keep = t >= t_from
            if not keep.any():
                continue
            axes[0][j].plot(t[keep], _smooth(d[:, 2] - target_ft)[keep], lw=1, color=COLOURS.get(m),
                            label=LABELS.get(m, m))
            axes[1][j].plot(t[keep], _smooth(d[:, 1])[keep], lw=1, color=COLOURS.get(m), label=LABELS.get(m, m))
            any_data = True
        axes[0][j].set_title(w)
        axes[0][j].axhline(9.0 - target_ft, color="k", ls=":", lw=0.8)
        axes[0][j].axhline(0.0, color="k", lw=0.5)
        axes[1][j].set_xlabel("time since contact (s)")
    axes[0][0].set_ylabel("(a) $F_T$ - 4 N (N)")
    axes[1][0].set_ylabel("(b) $F_N$ (N)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path if any_data else None
