#!/usr/bin/env python3
"""The peers' PCA after Gløersen & Federolf 2016 (`PLOS_R2` of Kieu et al.'s benchmark code,
github.com/dangkh/weightPCA-full) side by side with mocapfix, on the masks of
`benches/lwpca.py`: the same seed, the same markers and windows, the whole recording given
to the method with the hidden samples zeroed (their code's convention for missing), scored
on the hidden samples only (mean absolute error per coordinate).

Their code is not part of mocapfix: give the path of a checkout (`git clone
https://github.com/dangkh/weightPCA-full`) with --peer. Needs ezc3d and numpy (pip).

Usage: benches/peer_pca.py --peer PATH [--trials 10] [--seed 1] [--frames 370] [CMU_135_02.c3d]
"""
import argparse
import contextlib
import io
import os
import sys
import time

import ezc3d
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=os.path.join(HERE, "../../shared/data/mocap/cmu_135_02.c3d"))
ap.add_argument("--peer", required=True, help="a checkout of github.com/dangkh/weightPCA-full")
ap.add_argument("--trials", type=int, default=10)
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--frames", type=int, default=370)
a = ap.parse_args()
sys.path.insert(0, a.peer)
from algorithms.main import PLOS_R2  # noqa: E402  (the peers' code, from their checkout)

rng = np.random.default_rng(a.seed)
src = ezc3d.c3d(a.file)
points = src["data"]["points"][:3]  # 3 x markers x frames, mm
n_markers, n_frames = points.shape[1:]
full = points.transpose(2, 1, 0).reshape(n_frames, 3 * n_markers).astype(float)
if np.isnan(full).any():
    sys.exit(f"{a.file}: has missing samples; the benchmark needs a complete recording")
print(f"{os.path.basename(a.file)}: {n_markers} markers, {n_frames} frames; {a.trials} trials per count, seed {a.seed}; peers' PLOS_R2")
print("| markers hidden | MAE per coordinate mm (mean over trials) | min / max | s per trial |")
print("|---|---|---|---|")
for n in (3, 6, 9):
    maes, secs = [], []
    for t in range(a.trials):
        # The same draws as benches/lwpca.py.
        ms = rng.choice(n_markers, size=n, replace=False)
        start = int(rng.integers(0, n_frames - a.frames))
        cols = np.concatenate([[3 * m, 3 * m + 1, 3 * m + 2] for m in ms])
        hidden = np.zeros_like(full, dtype=bool)
        hidden[start:start + a.frames, cols] = True
        data = full.copy()
        data[hidden] = 0.0
        t0 = time.time()
        with contextlib.redirect_stdout(io.StringIO()):
            out = PLOS_R2(data)
        secs.append(time.time() - t0)
        maes.append(float(np.abs(out[hidden] - full[hidden]).mean()))
    print(f"| {n} | {np.mean(maes):.2f} | {min(maes):.2f} / {max(maes):.2f} | {np.mean(secs):.1f} |")
    sys.stdout.flush()
