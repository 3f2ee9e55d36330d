#!/usr/bin/env python3
"""The LWPCA-style benchmark (Kieu et al. 2022, PLoS ONE 17(8): e0272407): 3, 6 or 9
markers of CMU 135_02 hidden together for 370 frames (3.1 s at 120 Hz), the mean absolute
error per missing coordinate and the share filled.

Our own masks, from a fixed seed: for each trial, N markers drawn at random and a window
drawn at random; the mask is a copy of the recording with those samples missing, handed to
`mocapfix validate --scenario pipeline --mask-from MASK --jumps 0 --mask-start 0` (the
mask's frames on the same frames of the recording), so the stages run as
`correct` runs them and never see the hidden samples (the scenario hides them before any
stage runs and scores afterwards).

With `--alone`, the PCA over all markers (`engine::gpca`) is also scored by itself on the
same masks (`cargo build --release --example gpca_lwpca` first), so the estimator and the
pipeline's choice between it and the stages can be told apart.

Usage: benches/lwpca.py [--trials 10] [--seed 1] [--stages all] [--alone] [--mocapfix PATH] [CMU_135_02.c3d]
Needs ezc3d and numpy (pip).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import ezc3d
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=os.path.join(HERE, "../../shared/data/mocap/cmu_135_02.c3d"))
ap.add_argument("--trials", type=int, default=10)
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--frames", type=int, default=370)
ap.add_argument("--stages", default="all")
ap.add_argument("--mocapfix", default=os.path.join(HERE, "../target/release/mocapfix"))
ap.add_argument("--alone", action="store_true", help="also score engine::gpca alone on the same masks")
a = ap.parse_args()

rng = np.random.default_rng(a.seed)
src = ezc3d.c3d(a.file)
n_markers, n_frames = src["data"]["points"].shape[1:]
print(f"{os.path.basename(a.file)}: {n_markers} markers, {n_frames} frames; {a.trials} trials per count, seed {a.seed}, stages {a.stages}")
alone_bin = os.path.join(os.path.dirname(a.mocapfix), "examples", "gpca_lwpca")
if a.alone:
    print("| markers hidden | MAE per coordinate mm (mean over trials) | min / max | filled | PCA alone: MAE | min / max | filled |")
    print("|---|---|---|---|---|---|---|")
else:
    print("| markers hidden | MAE per coordinate mm (mean over trials) | min / max | filled |")
    print("|---|---|---|---|")
with tempfile.TemporaryDirectory() as tmp:
    for n in (3, 6, 9):
        maes, filled, hidden = [], 0, 0
        alone, alone_filled = [], 0
        for t in range(a.trials):
            ms = rng.choice(n_markers, size=n, replace=False)
            start = int(rng.integers(0, n_frames - a.frames))
            c = ezc3d.c3d(a.file)
            pts = c["data"]["points"]
            pts[:3, ms, start:start + a.frames] = np.nan
            c["data"]["points"] = pts
            c["data"]["meta_points"]["residuals"][:, ms, start:start + a.frames] = -1
            mask = os.path.join(tmp, f"mask_{n}_{t}.c3d")
            c.write(mask)
            out = os.path.join(tmp, f"r_{n}_{t}.json")
            subprocess.run([a.mocapfix, "validate", a.file, "--scenario", "pipeline", "--mask-from", mask,
                            "--jumps", "0", "--mask-start", "0", "--stages", a.stages, "--json", out],
                           check=True, stdout=subprocess.DEVNULL)
            row = json.load(open(out))["rows"][0]
            if row["fill_mae_per_coordinate_mm"] is not None:
                maes.append(row["fill_mae_per_coordinate_mm"])
            filled += row["filled"]
            hidden += row["hidden"]
            if a.alone:
                r = json.loads(subprocess.run([alone_bin, a.file, "--mask", mask], check=True,
                                              capture_output=True, text=True).stdout)
                if r["mae_per_coordinate_mm"] is not None:
                    alone.append(r["mae_per_coordinate_mm"])
                alone_filled += r["filled"]
        line = f"| {n} | {np.mean(maes):.2f} | {min(maes):.2f} / {max(maes):.2f} | {100 * filled / max(hidden, 1):.1f} % |"
        if a.alone:
            line += f" {np.mean(alone):.2f} | {min(alone):.2f} / {max(alone):.2f} | {100 * alone_filled / max(hidden, 1):.1f} % |"
        print(line)
        sys.stdout.flush()
