"""Load time of every scan of a data directory with all-pairs distances: first (empty cache) and cached.

    python benchmarks/load_scans.py [--data DIR]      (default: VLNDIST_R2R_DIR or ../shared/data/r2r)

Each figure is measured in a fresh Python process (so nothing is reused in memory), with an empty cache
directory for the first load and the cache it left for the second.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

CHILD = """
import sys, time
from vlndist.data import DataDir
t = time.perf_counter()
data = DataDir(sys.argv[1])
scans = data.scans()
dt = time.perf_counter() - t
print(f"{dt:.4f} {len(scans)} {sum(s.num_viewpoints for s in scans.values())}")
"""


def main() -> None:
    from vlndist.data.paths import r2r_dir

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    data = args.data or r2r_dir()
    if data is None:
        sys.exit("no data directory: pass --data or set VLNDIST_R2R_DIR")
    first, cached = [], []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, VLNDIST_CACHE=cache)
            for bucket in (first, cached):
                out = subprocess.run([sys.executable, "-c", CHILD, str(data)], env=env, check=True,
                                     capture_output=True, text=True).stdout.split()
                bucket.append(float(out[0]))
                n, v = out[1], out[2]
    print(f"{n} scans, {v} viewpoints from {data}")
    print("| load | min (s) | median (s) | max (s) |\n|---|---|---|---|")
    for name, xs in (("first (empty cache)", first), ("cached", cached)):
        xs = sorted(xs)
        print(f"| {name} | {xs[0]:.3f} | {xs[len(xs) // 2]:.3f} | {xs[-1]:.3f} |")


if __name__ == "__main__":
    main()
