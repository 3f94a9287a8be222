"""Exact kNN at the model's voxel levels: the numba backend (compiled lattice search, the
CPU default with numba installed), the grid backend (numpy, the default without numba), the
kdtree backend (scipy cKDTree candidates + the exactness pass) and scipy's cKDTree build +
query alone (the bar; not bound by the tie rule), on the same points, one thread, in one
run. Also the transfer searches (IDW stride-4 points <- 4 cm voxels, k = 8; pixel -> target
point, k = 1). Prints medians over repeats of the process CPU time (on a shared machine wall
time mostly measures waiting for a core), ratios, numba's first-call compile (or cache load)
cost and the machine's load.

    PYTHONPATH=$PWD python benchmarks/knn.py [--repeats 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def room_points(num_samples: int, seed: int = 0, size=(4.6, 3.8, 2.6)):
    """Points on the floor, ceiling and walls of a room and on eight boxes (furniture), with
    3 mm noise: a stand-in for a fused depth scan. float64 [num_samples,3]."""
    import torch

    g = torch.Generator().manual_seed(seed)
    X, Y, Z = size
    faces = [((0, 0, 0), (X, 0, 0), (0, Y, 0)), ((0, 0, Z), (X, 0, 0), (0, Y, 0)),
             ((0, 0, 0), (X, 0, 0), (0, 0, Z)), ((0, Y, 0), (X, 0, 0), (0, 0, Z)),
             ((0, 0, 0), (0, Y, 0), (0, 0, Z)), ((X, 0, 0), (0, Y, 0), (0, 0, Z))]
    for _ in range(8):
        ox, oy = (torch.rand(2, generator=g) * torch.tensor([X - 1.5, Y - 1.5])).tolist()
        dx, dy, dz = (0.3 + torch.rand(3, generator=g) * torch.tensor([1.2, 1.2, 1.0])).tolist()
        faces += [((ox, oy, dz), (dx, 0, 0), (0, dy, 0)), ((ox, oy, 0), (dx, 0, 0), (0, 0, dz)),
                  ((ox, oy + dy, 0), (dx, 0, 0), (0, 0, dz)), ((ox, oy, 0), (0, dy, 0), (0, 0, dz)),
                  ((ox + dx, oy, 0), (0, dy, 0), (0, 0, dz))]
    o, u, v = (torch.tensor([f[i] for f in faces], dtype=torch.float64) for i in range(3))
    area = torch.linalg.cross(u, v).norm(dim=1)
    face = torch.multinomial(area, num_samples, replacement=True, generator=g)
    a = torch.rand(num_samples, 1, generator=g, dtype=torch.float64)
    b = torch.rand(num_samples, 1, generator=g, dtype=torch.float64)
    noise = 0.003 * torch.randn(num_samples, 3, generator=g, dtype=torch.float64)
    return o[face] + a * u[face] + b * v[face] + noise


def voxel_centres(points, size: float):
    """The model's voxel tokens: mean point per occupied voxel (float32, voxelize order)."""
    from odinseg.geometry import scatter_mean, voxelize

    index, num = voxelize(points, size)
    return scatter_mean(points, index, num).to(points.dtype).float()


def median_seconds(fn, repeats: int) -> float:
    """Median CPU seconds of the process (one thread) over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        times.append(time.process_time() - start)
    return statistics.median(times)


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} on {os.cpu_count()} cores"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--samples", type=int, default=1_200_000,
                        help="surface samples of the room (about 200k voxels at 2 cm)")
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    from odinseg.geometry import knn
    from odinseg.geometry.knn import numba_available

    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, one thread; before: {load()}", flush=True)
    fast = numba_available()
    if fast:
        start, wall = time.process_time(), time.perf_counter()
        knn(torch.rand(64, 3), torch.rand(64, 3), 8, backend="numba")
        print(f"numba first call (compile, or load from its cache): "
              f"{time.process_time() - start:.2f} s CPU, {time.perf_counter() - wall:.2f} s wall")
    else:
        print("numba is not installed (pip install 'odinseg[fast]'): no numba column")
    scan = room_points(args.samples)
    cases = []
    levels = {size: voxel_centres(scan, size) for size in (0.02, 0.04, 0.08, 0.16)}
    for size, points in levels.items():
        cases.append((f"self kNN, {round(size * 100)} cm voxels", points, points, args.k))
    g = torch.Generator().manual_seed(1)
    pixels = levels[0.02][torch.randint(0, levels[0.02].shape[0], (150_000,), generator=g)]
    pixels = pixels + 0.004 * torch.randn(pixels.shape, generator=g)
    cases.append(("IDW 2 cm <- 4 cm voxels", levels[0.02], levels[0.04], args.k))
    cases.append(("pixel -> target (k=1)", pixels, levels[0.02], 1))
    rows = []
    header = (f"{'case':30s} {'M':>7s} {'N':>7s} {'numba ms':>8s} {'grid ms':>8s} "
              f"{'kdtree ms':>9s} {'cKDTree ms':>10s} {'numba vs cKDTree':>16s} "
              f"{'grid vs cKDTree':>15s} exact")
    print(header)
    for name, query, reference, k in cases:
        knn(query[:64], reference, k)  # warm-up: lazy imports
        q64, r64 = query.double().numpy(), reference.double().numpy()

        def ckdtree(r64=r64, q64=q64, k=k):
            cKDTree(r64).query(q64, k=k, workers=1)

        def timed(backend, q=query, r=reference, k=k):
            return median_seconds(lambda: knn(q, r, k, backend=backend), args.repeats)

        old = knn(query, reference, k, backend="kdtree")
        results = [knn(query, reference, k, backend=b) for b in ("grid", "numba")[:1 + fast]]
        exact = all(torch.equal(d, old[0]) and torch.equal(i, old[1]) for d, i in results)
        t_numba = timed("numba") if fast else float("nan")
        t_grid, t_old, t_ckd = timed("grid"), timed("kdtree"), median_seconds(ckdtree, args.repeats)
        row = {"case": name, "queries": query.shape[0], "references": reference.shape[0], "k": k,
               "numba_s": t_numba, "grid_s": t_grid, "kdtree_s": t_old, "ckdtree_s": t_ckd,
               "numba_vs_ckdtree": t_ckd / t_numba, "grid_vs_ckdtree": t_ckd / t_grid,
               "equal_to_kdtree": exact}
        rows.append(row)
        print(f"{name:30s} {query.shape[0]:7d} {reference.shape[0]:7d} {t_numba * 1e3:8.1f} "
              f"{t_grid * 1e3:8.1f} {t_old * 1e3:9.1f} {t_ckd * 1e3:10.1f} "
              f"{t_ckd / t_numba:15.2f}x {t_ckd / t_grid:14.2f}x {exact}", flush=True)
    print(f"after: {load()}")
    print("X vs cKDTree > 1 means backend X is faster than cKDTree build+query (CPU time); "
          "exact: numba == grid == kdtree backend (all follow the lowest-index tie rule)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "torch": torch.__version__, "numpy": np.__version__}, f,
                      indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
