"""Realism of simulated HDL-64 scans against real KITTI scans, as divergences on fixed statistics.

Real: the 60 scans of ../shared/data/kitti_mini (sequences 00-05, 10 consecutive scans each) and the reverse
revisit of ../shared/data/kitti_pairs/08 (frames 720 and 1500, aligned with its poses.txt and calib.txt).
Simulated: HDL-64 drives in each preset (seed 100), scans spread along each drive, consecutive pairs and
revisit pairs from the ground truth.

Statistics (per scan, pooled over the scans of a set) and how each is compared with the real one:
  range       histogram of point ranges, 2.5 m bins to 100 m                 Jensen-Shannon divergence (base 2)
  height      histogram of z in the sensor frame, 0.25 m bins, -4..6 m      Jensen-Shannon divergence
  nn_spacing  histogram of log10 nearest-neighbour distance (10k points)    Jensen-Shannon divergence
  beam_ret    return ratio per group of 4 beams (points / rays fired)        mean |sim - real| / mean real
  column_ret  return ratio per 10 deg of azimuth                            mean |sim - real| / mean real
  ground      share of points on the ground (within 0.25 m of the lowest point of their 2 m cell, that cell
              lower than 0.8 m under the sensor)                             |sim - real| / real
  revisit     share of points with no neighbour within 0.5 m in the other visit of the same place, after
              alignment (ground truth + point-to-point ICP), both ways averaged  |sim - real| / real
  consecutive the same between consecutive scans (0.1 s apart)              |sim - real| / real
The summary is the mean of the eight divergences (0 = indistinguishable on these statistics).

Writes docs/img/sim_vs_kitti_panorama.png, sim_vs_kitti_topview.png and sim_vs_kitti_stats.png (the
distributions of KITTI and of the simulation, and with --before those of an earlier run beside them).

Run: .venv/bin/python bench/sim_realism.py [--scans 10] [--presets urban,suburban,campus] [--save out.json]
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from spherevlad_ros.io.scan_io import read_kitti_bin
from spherevlad_ros.sim import get_sensor, simulate_drive

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "data"
RANGE_BINS = np.arange(0.0, 100.01, 2.5)
HEIGHT_BINS = np.arange(-4.0, 6.01, 0.25)
NN_BINS = np.arange(-2.5, 0.51, 0.1)
AZ_BINS = np.linspace(-np.pi, np.pi, 37)
HDL64 = get_sensor("hdl64")
# Beam groups: edges halfway between every 4th nominal beam elevation (tolerant to calibration differences).
_EL = np.sort(np.deg2rad(np.asarray(HDL64.elevations_deg)))
EL_BINS = np.concatenate([[_EL[0] - 0.01], 0.5 * (_EL[3:-1:4] + _EL[4::4]), [_EL[-1] + 0.01]])
STATS = ("range", "height", "nn_spacing", "beam_ret", "column_ret", "ground", "revisit", "consecutive")


def _hist(values: np.ndarray, bins: np.ndarray) -> np.ndarray:
    h = np.histogram(np.clip(values, bins[0], bins[-1] - 1e-9), bins=bins)[0].astype(np.float64)
    return h / max(h.sum(), 1.0)


def ground_mask(points: np.ndarray, cell: float = 2.0) -> np.ndarray:
    """Points within 0.25 m of the lowest point of their cell, where that cell lies > 0.8 m below the sensor."""
    ij = np.floor(points[:, :2] / cell).astype(np.int64)
    key = (ij[:, 0] + 100000) * 200003 + ij[:, 1]
    _, inv = np.unique(key, return_inverse=True)
    low = np.full(inv.max() + 1, np.inf)
    np.minimum.at(low, inv, points[:, 2])
    return (points[:, 2] - low[inv] < 0.25) & (low[inv] < -0.8)


def scan_stats(points: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-scan statistics (histograms and profiles) of one (N, >=3) scan in its sensor frame."""
    p = points[:, :3].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    p, r = p[r > 0.1], r[r > 0.1]
    el = np.arcsin(np.clip(p[:, 2] / r, -1, 1))
    az = np.arctan2(p[:, 1], p[:, 0])
    tree = cKDTree(p)
    q = p[rng.choice(len(p), min(10000, len(p)), replace=False)]
    nn = tree.query(q, k=2)[0][:, 1]
    beams_per_group = np.histogram(_EL, bins=EL_BINS)[0]
    return {
        "range": _hist(r, RANGE_BINS),
        "height": _hist(p[:, 2], HEIGHT_BINS),
        "nn_spacing": _hist(np.log10(np.maximum(nn, 1e-3)), NN_BINS),
        "beam_ret": np.histogram(el, bins=EL_BINS)[0] / (beams_per_group * HDL64.columns),
        "column_ret": np.histogram(az, bins=AZ_BINS)[0] / (HDL64.beams * HDL64.columns / (len(AZ_BINS) - 1)),
        "ground": np.array([ground_mask(p).mean()]),
    }


def _icp(src: np.ndarray, dst: np.ndarray, T: np.ndarray, iters: int = 20) -> np.ndarray:
    """Point-to-point ICP refinement of T (src -> dst) on 0.5 m voxel subsamples, correspondences within 1 m."""

    def vox(p: np.ndarray) -> np.ndarray:
        _, first = np.unique(np.floor(p / 0.5).astype(np.int64), axis=0, return_index=True)
        return p[np.sort(first)]

    s, tree = vox(src), cKDTree(vox(dst))
    for _ in range(iters):
        moved = s @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(moved, distance_upper_bound=1.0)
        ok = np.isfinite(d)
        if ok.sum() < 100:
            break
        a, b = moved[ok], tree.data[j[ok]]
        ca, cb = a.mean(0), b.mean(0)
        u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
        R = vt.T @ np.diag([1, 1, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, cb - R @ ca
        T = step @ T
    return T


def change_share(a: np.ndarray, b: np.ndarray, T_ab: np.ndarray, max_range: float = 50.0) -> float:
    """Share of points (within max_range) without a neighbour within 0.5 m in the other scan, both ways averaged.

    T_ab maps scan b into scan a's frame (refined by ICP first)."""
    pa, pb = a[:, :3].astype(np.float64), b[:, :3].astype(np.float64)
    pa = pa[np.linalg.norm(pa, axis=1) < max_range]
    pb = pb[np.linalg.norm(pb, axis=1) < max_range]
    T = _icp(pb, pa, T_ab)
    pb_a = pb @ T[:3, :3].T + T[:3, 3]
    d_ab = cKDTree(pb_a).query(pa, distance_upper_bound=0.5)[0]
    d_ba = cKDTree(pa).query(pb_a, distance_upper_bound=0.5)[0]
    return 0.5 * (float(np.mean(~np.isfinite(d_ab))) + float(np.mean(~np.isfinite(d_ba))))


def _kitti_lidar_poses(seq: Path) -> np.ndarray:
    """LiDAR poses inv(Tr) @ P @ Tr; a leading frame-number column (kitti_pairs) is dropped."""
    from spherevlad_ros.io.datasets import read_kitti_calib_tr

    rows = np.loadtxt(seq / "poses.txt", ndmin=2)[:, -12:]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    Tr = read_kitti_calib_tr(seq / "calib.txt")
    return np.linalg.inv(Tr) @ poses @ Tr


def real_set(root: Path) -> dict:
    """Scans, consecutive pairs and the revisit pair of the real data."""
    scans, consecutive = [], []
    for seq in sorted((root / "kitti_mini" / "sequences").glob("*")):
        poses = _kitti_lidar_poses(seq)
        files = sorted((seq / "velodyne").glob("*.bin"))
        seq_scans = [read_kitti_bin(f) for f in files]
        scans += seq_scans
        for k in (0, 4, 8):
            i, j = int(files[k].stem), int(files[k + 1].stem)
            consecutive.append((seq_scans[k], seq_scans[k + 1], np.linalg.inv(poses[i]) @ poses[j]))
    pair = root / "kitti_pairs" / "08"
    revisits = []
    if pair.exists():
        poses = _kitti_lidar_poses(pair)
        a, b = (read_kitti_bin(f) for f in sorted((pair / "velodyne").glob("*.bin")))
        revisits.append((a, b, np.linalg.inv(poses[0]) @ poses[1]))
    return {"scans": scans, "consecutive": consecutive, "revisits": revisits}


def _render(drive, k: int) -> np.ndarray:
    scan = getattr(drive, "scan", None)
    if scan is not None:
        return scan(k).points
    from spherevlad_ros.sim import render_scan

    return render_scan(drive.world, drive.sensor, drive.frames[k].pose, rng=k)


def sim_set(preset: str, n_scans: int, seed: int) -> dict:
    """Scans spread along a revisiting drive, 5 consecutive pairs and up to 8 revisit pairs (4 reverse, 4 same)."""
    from spherevlad_ros.sim import SimDrive

    lazy = hasattr(SimDrive, "scan")  # sweeps rendered when asked for (else: the whole drive would be rendered)
    drive = simulate_drive(preset, "hdl64", seed=seed, length=600.0, revisit="both", render=lazy)
    poses = drive.poses
    n = len(poses)
    picks = np.linspace(5, n - 6, n_scans).astype(int)
    scans = [_render(drive, int(k)) for k in picks]
    consecutive = []
    for k in picks[:: max(1, n_scans // 5)][:5]:
        consecutive.append(
            (scans[list(picks).index(k)], _render(drive, int(k) + 1), np.linalg.inv(poses[k]) @ poses[k + 1])
        )
    pairs = drive.revisits(radius=3.0)
    chosen = []
    for same in (False, True):
        cand = [(i, j) for i, j, s in pairs if s == same]
        chosen += cand[len(cand) // 8 :: max(1, len(cand) // 4)][:4]
    revisits = [(_render(drive, i), _render(drive, j), np.linalg.inv(poses[i]) @ poses[j]) for i, j in chosen]
    return {"scans": scans, "consecutive": consecutive, "revisits": revisits}


def summarise(data: dict) -> dict[str, np.ndarray | float]:
    rng = np.random.default_rng(0)
    per = [scan_stats(s, rng) for s in data["scans"]]
    out: dict[str, np.ndarray | float] = {k: np.mean([p[k] for p in per], axis=0) for k in per[0]}
    out["ground"] = float(np.asarray(out["ground"])[0])
    out["points"] = float(np.mean([len(s) for s in data["scans"]]))
    out["revisit"] = float(np.mean([change_share(*x) for x in data["revisits"]])) if data["revisits"] else np.nan
    out["consecutive"] = float(np.mean([change_share(*x) for x in data["consecutive"]]))
    return out


def _js(p: np.ndarray, q: np.ndarray) -> float:
    m = 0.5 * (p + q)

    def kl(a: np.ndarray) -> float:
        ok = a > 0
        return float(np.sum(a[ok] * np.log2(a[ok] / m[ok])))

    return 0.5 * kl(p) + 0.5 * kl(q)


def divergences(sim: dict, real: dict) -> dict[str, float]:
    """One number per statistic (0 = same as real) and their mean as `summary`."""
    d = {k: _js(sim[k], real[k]) for k in ("range", "height", "nn_spacing")}
    for k in ("beam_ret", "column_ret"):
        d[k] = float(np.mean(np.abs(sim[k] - real[k])) / np.mean(real[k]))
    for k in ("ground", "revisit", "consecutive"):
        d[k] = abs(float(sim[k]) - float(real[k])) / float(real[k])
    d["summary"] = float(np.mean([d[k] for k in STATS]))
    return d


def _save_small(fig, path: Path) -> None:
    """PNG with a reduced palette so the docs stay light (< 200 KB)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    Image.open(buf).convert("RGB").quantize(colors=64).save(path, optimize=True)


def panorama(points: np.ndarray, size: int = 64) -> np.ndarray:
    """size x size range image (rows = polar angle from the zenith, columns = azimuth), nearest point, 0 = empty."""
    r = np.linalg.norm(points[:, :3], axis=1)
    p, r = points[r > 0], r[r > 0]
    beta = np.arccos(np.clip(p[:, 2] / r, -1, 1))
    alpha = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    row = np.minimum((beta / np.pi * size).astype(int), size - 1)
    col = np.minimum((alpha / (2 * np.pi) * size).astype(int), size - 1)
    img = np.full(size * size, np.inf)
    np.minimum.at(img, row * size + col, r)
    img[np.isinf(img)] = 0.0
    return img.reshape(size, size)


def pictures(examples: dict[str, np.ndarray], stats: dict[str, dict], out_dir: Path) -> None:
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
    # The distributions themselves: real against each simulated set.
    fig, axes = plt.subplots(1, 5, figsize=(17, 3.2))
    centres = {
        "range": 0.5 * (RANGE_BINS[1:] + RANGE_BINS[:-1]),
        "height": 0.5 * (HEIGHT_BINS[1:] + HEIGHT_BINS[:-1]),
        "nn_spacing": 0.5 * (NN_BINS[1:] + NN_BINS[:-1]),
        "beam_ret": np.rad2deg(0.5 * (EL_BINS[1:] + EL_BINS[:-1])),
        "column_ret": np.rad2deg(0.5 * (AZ_BINS[1:] + AZ_BINS[:-1])),
    }
    xlabel = {
        "range": "range (m)",
        "height": "z in sensor frame (m)",
        "nn_spacing": "log10 NN distance (m)",
        "beam_ret": "beam elevation (deg)",
        "column_ret": "azimuth (deg)",
    }
    for ax, k in zip(axes, centres, strict=True):
        for name, s in stats.items():
            style = {"lw": 2.4, "color": "k"} if name.startswith("KITTI") else {"lw": 1.2}
            if "before" in name:
                style = {"lw": 1.2, "ls": "--", "color": "tab:red"}
            ax.plot(centres[k], s[k], label=name, **style)
        ax.set_xlabel(xlabel[k], fontsize=8)
        ax.set_title(k, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    _save_small(fig, out_dir / "sim_vs_kitti_stats.png")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shared", type=Path, default=SHARED)
    ap.add_argument("--scans", type=int, default=16, help="simulated scans per preset")
    ap.add_argument("--presets", default="urban,suburban,campus")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--img", type=Path, default=REPO / "docs" / "img")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--save", type=Path, default=None, help="write the figures as JSON here")
    ap.add_argument("--before", type=Path, default=None, help="a --save JSON of an earlier run: drawn beside this one")
    args = ap.parse_args()
    if not (args.shared / "kitti_mini").exists():
        raise SystemExit(f"{args.shared / 'kitti_mini'} is absent: nothing real to compare with")
    real_data = real_set(args.shared)
    real = summarise(real_data)
    stats = {"KITTI": real}
    sims = {}
    for preset in [p for p in args.presets.split(",") if p]:
        sims[preset] = sim_set(preset, args.scans, args.seed)
        stats[f"sim {preset}"] = summarise(sims[preset])
    pooled = {k: [x for s in sims.values() for x in s[k]] for k in ("scans", "consecutive", "revisits")}
    stats["sim (all presets)"] = summarise(pooled)
    print("| set | points/scan | ground | revisit change | consecutive change |")
    print("|---|---|---|---|---|")
    for name, s in stats.items():
        print(
            f"| {name} | {s['points']:.0f} | {100 * s['ground']:.1f}% | {100 * s['revisit']:.1f}% | "
            f"{100 * s['consecutive']:.1f}% |"
        )
    print()
    print("| divergence from KITTI | " + " | ".join(STATS) + " | summary |")
    print("|---|" + "---|" * (len(STATS) + 1))
    figures = {}
    for name, s in stats.items():
        if name == "KITTI":
            continue
        d = divergences(s, real)
        figures[name] = d
        print(f"| {name} | " + " | ".join(f"{d[k]:.3f}" for k in STATS) + f" | **{d['summary']:.3f}** |")
    if args.save:
        raw = {n: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()} for n, s in stats.items()}
        args.save.write_text(json.dumps({"divergence": figures, "stats": raw}, indent=1) + "\n")
    if not args.no_pictures:
        examples = {"KITTI 00/000000": real_data["scans"][0]}
        examples.update({f"sim {p}": s["scans"][len(s["scans"]) // 2] for p, s in sims.items()})
        curves = {"KITTI": real}
        if args.before:
            old = json.loads(args.before.read_text())["stats"]["sim (all presets)"]
            curves["sim before (all presets)"] = {k: np.asarray(v) for k, v in old.items()}
        curves["sim (all presets)"] = stats["sim (all presets)"]
        pictures(examples, curves, args.img)
        print(f"pictures in {args.img}")


if __name__ == "__main__":
    main()
