#!/usr/bin/env python3
"""The peers' own LWPCA protocol, rebuilt from their repository (Kieu et al. 2022, PLoS ONE
17(8): e0272407; github.com/dangkh/weightPCA-full), side by side with mocapfix.

Their CMU configuration (`arguments.py`) takes the 400-frame test sample at frames 750..1150
of CMU 135_02 (`missing_index`); their `generate_mm_multiple.py` hides N of the first 40
markers, each for 350 frames from a start drawn in 1..50; their `Gloersen_main.py` gives the
PCA after Gløersen & Federolf (`PLOS_R2`) the 400 frames alone, missing samples zeroed, and
scores the mean absolute error per missing coordinate. Their masks for several markers are
not in the repository (only a generator), so the masks here come from the same generator
with a fixed seed.

Scored on the same masks:
- peers, sample alone: `PLOS_R2` on the 400 frames, as their script runs it;
- peers, whole recording: `PLOS_R2` given every frame of the recording, the test sample's
  hidden samples zeroed;
- mocapfix PCA alone (`engine::gpca`, `cargo build --release --example gpca_lwpca`) and the
  whole pipeline (`mocapfix validate --scenario pipeline --jumps 0 --mask-start 0`), both
  given the whole recording with the test sample's samples hidden (a 400-frame file alone is
  too short for mocapfix: the PCA needs 60 training frames beside a gap, the learned stage
  200 frames, and both say so).
No method sees the hidden samples.

Usage: benches/peer_protocol.py --peer PATH [--trials 10] [--seed 1] [--start 750] [CMU_135_02.c3d]
Needs ezc3d and numpy (pip) and a checkout of the peers' code (not part of mocapfix).
"""
import argparse
import contextlib
import io
import json
import os
import random
import subprocess
import sys
import tempfile

import ezc3d
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("file", nargs="?", default=os.path.join(HERE, "../../shared/data/mocap/cmu_135_02.c3d"))
ap.add_argument("--peer", required=True, help="a checkout of github.com/dangkh/weightPCA-full")
ap.add_argument("--trials", type=int, default=10)
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--start", type=int, default=750, help="first frame of the 400-frame test sample")
ap.add_argument("--mocapfix", default=os.path.join(HERE, "../target/release/mocapfix"))
a = ap.parse_args()
sys.path.insert(0, a.peer)
from algorithms.main import PLOS_R2  # noqa: E402  (the peers' code, from their checkout)

SAMPLE, GAP = 400, 350  # their length3D and their generator's `frames`
alone_bin = os.path.join(os.path.dirname(a.mocapfix), "examples", "gpca_lwpca")
src = ezc3d.c3d(a.file)
pts = src["data"]["points"][:3]  # 3 x markers x frames, mm
n_markers, n_frames = pts.shape[1:]
full = pts.transpose(2, 1, 0).reshape(n_frames, 3 * n_markers).astype(float)
if np.isnan(full).any():
    sys.exit(f"{a.file}: has missing samples; the benchmark needs a complete recording")
s0 = a.start
if s0 + SAMPLE > n_frames:
    sys.exit(f"{a.file}: has {n_frames} frames; the test sample needs {s0 + SAMPLE}")
random.seed(a.seed)
np.random.seed(a.seed)
print(f"{os.path.basename(a.file)}: test sample frames {s0}..{s0 + SAMPLE}, each hidden marker "
      f"{GAP} frames; {a.trials} trials per count, seed {a.seed}")
print("| markers hidden | peers, sample alone | peers, whole recording | mocapfix PCA alone | mocapfix pipeline |")
print("|---|---|---|---|---|")


def peer(data, hidden):
    z = data.copy()
    z[hidden] = 0.0
    with contextlib.redirect_stdout(io.StringIO()):
        out = PLOS_R2(z)
    return float(np.abs(out[hidden] - data[hidden]).mean())


with tempfile.TemporaryDirectory() as tmp:
    for n in (3, 6, 9):
        res = {k: [] for k in ("sample", "whole", "alone", "pipeline")}
        for t in range(a.trials):
            # Their generator: the markers but the last shuffled, the first n hidden, each
            # from its own start.
            joints = np.arange(n_markers - 1)
            np.random.shuffle(joints)
            hid = np.zeros((SAMPLE, n_markers), dtype=bool)
            for k in range(n):
                st = random.randint(1, SAMPLE - GAP)
                hid[st:st + GAP, joints[k]] = True
            whole = np.zeros((n_frames, n_markers), dtype=bool)
            whole[s0:s0 + SAMPLE] = hid
            cols = np.repeat(whole, 3, axis=1)
            res["sample"].append(peer(full[s0:s0 + SAMPLE], cols[s0:s0 + SAMPLE]))
            res["whole"].append(peer(full, cols))
            c = ezc3d.c3d(a.file)
            p = c["data"]["points"]
            p[:3, whole.T] = np.nan
            c["data"]["points"] = p
            c["data"]["meta_points"]["residuals"][:, whole.T] = -1
            mask = os.path.join(tmp, f"mask_{n}_{t}.c3d")
            c.write(mask)
            r = json.loads(subprocess.run([alone_bin, a.file, "--mask", mask], check=True,
                                          capture_output=True, text=True).stdout)
            res["alone"].append(r["mae_per_coordinate_mm"])
            out = os.path.join(tmp, "p.json")
            subprocess.run([a.mocapfix, "validate", a.file, "--scenario", "pipeline", "--mask-from", mask,
                            "--jumps", "0", "--mask-start", "0", "--json", out],
                           check=True, stdout=subprocess.DEVNULL)
            res["pipeline"].append(json.load(open(out))["rows"][0]["fill_mae_per_coordinate_mm"])

        def cell(v):
            v = [x for x in v if x is not None]
            return f"{np.mean(v):.2f} ({min(v):.2f} / {max(v):.2f})" if v else "-"
        print(f"| {n} | " + " | ".join(cell(res[k]) for k in ("sample", "whole", "alone", "pipeline")) + " |")
        sys.stdout.flush()
