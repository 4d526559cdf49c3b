"""Realism of simulated HDL-64 scans against the real KITTI scans in ../shared/data/kitti_mini.

Prints a Markdown table (points per scan, range histogram, ground fraction, empty panorama pixels, intensity)
and writes docs/img/sim_vs_kitti_panorama.png and docs/img/sim_vs_kitti_topview.png.

Run: .venv/bin/python bench/sim_realism.py [--kitti ../shared/data/kitti_mini/sequences] [--scans 20]
"""

from __future__ import annotations

import argparse
import io
import itertools
from pathlib import Path

import numpy as np

from spherevlad_ros.scan_io import read_kitti_bin
from spherevlad_ros.sim import simulate_drive

REPO = Path(__file__).resolve().parent.parent
RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, np.inf)
MOUNT = 1.73  # KITTI's HDL-64 height over the road, and the simulated one


def panorama(points: np.ndarray, size: int = 64) -> np.ndarray:
    """size x size range image: rows = polar angle beta from the zenith (0..pi), columns = azimuth; nearest point
    per pixel, 0 where empty."""
    r = np.linalg.norm(points[:, :3], axis=1)
    ok = r > 0
    p, r = points[ok], r[ok]
    beta = np.arccos(np.clip(p[:, 2] / r, -1, 1))
    alpha = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    row = np.minimum((beta / np.pi * size).astype(int), size - 1)
    col = np.minimum((alpha / (2 * np.pi) * size).astype(int), size - 1)
    img = np.full(size * size, np.inf)
    np.minimum.at(img, row * size + col, r)
    img[np.isinf(img)] = 0.0
    return img.reshape(size, size)


def stats(scans: list[np.ndarray]) -> dict[str, float | np.ndarray]:
    n = np.array([len(s) for s in scans])
    r = np.concatenate([np.linalg.norm(s[:, :3], axis=1) for s in scans])
    hist = np.histogram(r, bins=RANGE_BINS)[0] / len(r)
    ground = np.mean(np.concatenate([s[:, 2] < -MOUNT + 0.3 for s in scans]))
    empty = np.mean([np.mean(panorama(s) == 0) for s in scans])
    inten = np.mean(np.concatenate([s[:, 3] for s in scans]))
    return {
        "points": n.mean(),
        "points_sd": n.std(),
        "range_median": float(np.median(r)),
        "hist": hist,
        "ground": ground,
        "empty": empty,
        "intensity": inten,
    }


def kitti_scans(root: Path) -> list[np.ndarray]:
    return [read_kitti_bin(p) for p in sorted(root.glob("*/velodyne/*.bin"))]


def sim_scans(preset: str, n: int, seed: int) -> list[np.ndarray]:
    drive = simulate_drive(preset, "hdl64", seed=seed, length=n * 10.0, revisit="none", scan_spacing=10.0)
    return [f.points for f in drive.frames][:n]


def table(rows: dict[str, dict]) -> str:
    labels = [f"{a:g}-{b:g} m" if np.isfinite(b) else f">{a:g} m" for a, b in itertools.pairwise(RANGE_BINS)]
    head = ["", "points/scan", "median range", *labels, "ground", "empty pano px", "mean intensity"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in rows.items():
        cells = [name, f"{s['points']:.0f} +- {s['points_sd']:.0f}", f"{s['range_median']:.1f} m"]
        cells += [f"{100 * h:.1f}%" for h in s["hist"]]
        cells += [f"{100 * s['ground']:.1f}%", f"{100 * s['empty']:.1f}%", f"{s['intensity']:.2f}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _save_small(fig, path: Path) -> None:
    """PNG with a reduced palette so the docs stay light (< 200 KB)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    img = Image.open(buf).convert("RGB").quantize(colors=64)
    img.save(path, optimize=True)


def pictures(examples: dict[str, np.ndarray], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(examples)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 3.2))
    for ax, (name, pts) in zip(axes, examples.items(), strict=True):
        img = panorama(pts)
        ax.imshow(np.where(img > 0, img, np.nan), cmap="viridis", vmin=0, vmax=50, interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("azimuth (64 px)", fontsize=7)
        ax.set_ylabel("beta from zenith (64 px)", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle("64x64 spherical panoramas (nearest range, m; white = empty)", fontsize=9)
    fig.tight_layout()
    _save_small(fig, out_dir / "sim_vs_kitti_panorama.png")
    plt.close(fig)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 3.2))
    for ax, (name, pts) in zip(axes, examples.items(), strict=True):
        h, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=240, range=[[-40, 40], [-40, 40]])
        ax.imshow(np.log1p(h).T, origin="lower", extent=(-40, 40, -40, 40), cmap="gray_r", interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=6)
    fig.suptitle("top views, 80 m x 80 m around the sensor (x forward), log point density", fontsize=9)
    fig.tight_layout()
    _save_small(fig, out_dir / "sim_vs_kitti_topview.png")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti_mini" / "sequences")
    ap.add_argument("--scans", type=int, default=20, help="simulated scans per preset")
    ap.add_argument("--img", type=Path, default=REPO / "docs" / "img")
    args = ap.parse_args()
    rows, examples = {}, {}
    if args.kitti.exists():
        real = kitti_scans(args.kitti)
        rows[f"KITTI ({len(real)} scans, seq 00-05)"] = stats(real)
        examples["KITTI 00/000000"] = real[0]
    else:
        print(f"{args.kitti} is absent: simulated rows only")
    for preset in ("urban", "suburban", "campus"):
        sim = sim_scans(preset, args.scans, seed=100)
        rows[f"sim {preset} ({len(sim)} scans)"] = stats(sim)
        examples[f"sim {preset}"] = sim[len(sim) // 2]
    print(table(rows))
    pictures(examples, args.img)
    print(f"pictures in {args.img}")


if __name__ == "__main__":
    main()
