"""Oracle: read a C3D file with ezc3d (an independent C++ reader) and print what it sees as JSON.

Used by tests/oracle.rs to check that C3D files written by mocapfix read the same elsewhere.
"""
import json
import sys

import ezc3d
import numpy as np

c = ezc3d.c3d(sys.argv[1])
points = c["data"]["points"]  # 4 x markers x frames, NaN where the residual says invalid
p = c["parameters"]["POINT"]
print(json.dumps({
    "frames": int(points.shape[2]),
    "markers": int(points.shape[1]),
    "rate_hz": float(p["RATE"]["value"][0]),
    "units": p["UNITS"]["value"][0],
    "labels": list(p["LABELS"]["value"]),
    "missing": int(np.isnan(points[0]).sum()),
    "first_valid_xyz": [float(v) for v in points[:3, 0, 0]] if not np.isnan(points[0, 0, 0]) else None,
}))
