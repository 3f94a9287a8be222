"""Geometry benchmark: exact kNN backends vs chunked brute force; voxel pooling.

    python benchmarks/geometry.py [--sizes 50000,200000,1000000] [--json OUT]

kNN (k=8, self-search of N points uniform in an 8 x 8 x 3 m box): the backend that
``odinseg.geometry.knn`` picks for the device ("auto") against the chunked brute-force
reference, the algorithm of the official code (``torch.cdist`` + ``topk``), here chunked to
the same memory budget because the official one-shot N x N matrix does not fit. When N * N
exceeds ``--brute-max-pairs`` the reference runs on the first queries only and its time is
extrapolated linearly in the number of queries (its cost is exactly linear in M); the table
says so. Each measurement runs in a fresh process; peak memory = peak RSS (VmHWM, reset
through /proc/self/clear_refs) minus RSS before the call, so it counts torch, numpy and scipy
allocations alike (Linux only; elsewhere reported as null).

Voxel pooling: 25 views of 60 x 80 samples (stride 4 of 240 x 320) in a box-shaped room,
2 cm voxels, 256 channels: unproject, voxelize, scatter_mean forward and forward+backward,
against torch.unique(dim=0) voxel keys and scatter_reduce("mean") in the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import re
import time


def _rss_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            match = re.search(field + r":\s+(\d+)", f.read())
        return int(match.group(1)) if match else None
    except OSError:
        return None


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _measured(fn):
    """Run fn() once; return (result, seconds, peak extra MiB or None)."""
    resettable = _reset_peak()
    before = _rss_kib("VmRSS")
    start = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - start
    peak = _rss_kib("VmHWM")
    extra = (peak - before) / 1024 if resettable and peak is not None and before else None
    return result, seconds, extra


def _cloud(num_points: int, seed: int):
    import torch

    g = torch.Generator().manual_seed(seed)
    return torch.rand(num_points, 3, generator=g) * torch.tensor([8.0, 8.0, 3.0])


def _brute_chunked(query, reference, k: int, chunk_bytes: int):
    """The official algorithm (cdist + topk), chunked over queries to a memory budget."""
    import torch

    rows = max(1, chunk_bytes // (2 * reference.shape[0] * reference.element_size()))
    distances, indices = [], []
    for lo in range(0, query.shape[0], rows):
        block = torch.cdist(query[lo:lo + rows], reference)  # [rows,N]
        d, i = block.topk(k, dim=1, largest=False, sorted=True)
        distances.append(d)
        indices.append(i)
    return torch.cat(distances), torch.cat(indices)


def _knn_job(job: dict) -> dict:
    """One measurement in a fresh process (job: kind, n, k, threads, ...)."""
    import torch

    torch.set_num_threads(job["threads"])
    from odinseg.geometry import choose_backend, knn

    points = _cloud(job["n"], seed=job["n"])
    queries = points[: job["queries"]]
    knn(points[:64], points[:64], job["k"])  # warm-up: lazy imports (scipy) are not timed
    _brute_chunked(points[:64], points[:64], job["k"], job["chunk_bytes"])
    if job["kind"] == "chosen":
        (d, i), seconds, extra = _measured(lambda: knn(queries, points, job["k"]))
        backend = choose_backend(points.device)
    else:
        (d, i), seconds, extra = _measured(
            lambda: _brute_chunked(queries, points, job["k"], job["chunk_bytes"]))
        backend = "cdist+topk"
    out = {"backend": backend, "seconds": seconds, "peak_extra_mib": extra}
    if job.get("save_indices"):
        out["indices"] = i[: job["save_indices"]].tolist()
    return out


def _run(job: dict) -> dict:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(_knn_job, (job,))


def bench_knn(sizes: list[int], k: int, threads: int, max_pairs: float,
              chunk_bytes: int) -> list[dict]:
    from odinseg.geometry import knn

    rows = []
    for n in sizes:
        brute_queries = min(n, max(1, int(max_pairs // n)))
        compare = min(brute_queries, 20000)
        job = {"n": n, "k": k, "threads": threads, "chunk_bytes": chunk_bytes}
        chosen = _run({**job, "kind": "chosen", "queries": n})
        check = _run({**job, "kind": "chosen", "queries": compare, "save_indices": compare})
        brute = _run({**job, "kind": "brute", "queries": brute_queries, "save_indices": compare})
        scale = n / brute_queries
        differ = [q for q, (a, b) in enumerate(zip(check["indices"], brute["indices"]))
                  if sorted(a) != sorted(b)]
        # Where the float32 cdist reference disagrees, the float64 brute force decides.
        points = _cloud(n, seed=n)
        exact = knn(points[differ], points, k, backend="brute")[1].tolist() if differ else []
        ours_exact = all(check["indices"][q] == e for q, e in zip(differ, exact))
        row = {
            "n": n, "k": k, "backend": chosen["backend"],
            "seconds": chosen["seconds"], "peak_extra_mib": chosen["peak_extra_mib"],
            "bytes_per_neighbour": (chosen["peak_extra_mib"] * 2**20 / (n * k)
                                    if chosen["peak_extra_mib"] is not None else None),
            "brute_seconds": brute["seconds"] * scale,
            "brute_measured_queries": brute_queries,
            "brute_extrapolated": brute_queries < n,
            "brute_peak_extra_mib": brute["peak_extra_mib"],
            "speedup": brute["seconds"] * scale / chosen["seconds"],
            "neighbour_sets_equal_to_brute": 1 - len(differ) / compare,
            "compared_queries": compare,
            "ours_match_float64_where_different": ours_exact,
        }
        rows.append(row)
        print(f"  kNN N={n}: {row['seconds']:.2f} s vs {row['brute_seconds']:.1f} s", flush=True)
    return rows


def _room_views(num_views: int, height: int, width: int):
    """Depth of a 6 x 5 x 3 m box room seen from cameras on a loop, by ray casting."""
    import torch

    fx = fy = 0.5 * width / math.tan(math.radians(58) / 2)  # ScanNet-like 58 deg FOV
    k = torch.tensor([[fx, 0, (width - 1) / 2], [0, fy, (height - 1) / 2], [0, 0, 1]])
    room = torch.tensor([6.0, 5.0, 3.0])
    rows, cols = torch.meshgrid(torch.arange(height, dtype=torch.float32),
                                torch.arange(width, dtype=torch.float32), indexing="ij")
    rays = torch.stack([(cols - k[0, 2]) / fx, (rows - k[1, 2]) / fy,
                        torch.ones_like(cols)], -1)  # [H,W,3] camera frame, z = 1
    depth, poses = [], []
    for v in range(num_views):
        angle = 2 * math.pi * v / num_views
        centre = torch.tensor([3 + 1.5 * math.cos(angle), 2.5 + 1.2 * math.sin(angle), 1.5])
        yaw = angle + math.pi / 2
        forward = torch.tensor([math.cos(yaw), math.sin(yaw), -0.2])
        forward = forward / forward.norm()
        right = torch.linalg.cross(forward, torch.tensor([0.0, 0.0, 1.0]))
        right = right / right.norm()
        down = torch.linalg.cross(forward, right)
        rotation = torch.stack([right, down, forward], 1)  # camera axes in world columns
        world = rays @ rotation.T  # [H,W,3]
        t_hit = torch.full((height, width), float("inf"))
        for axis in range(3):
            comp = world[..., axis]
            for wall in (0.0, float(room[axis])):
                t = (wall - centre[axis]) / comp
                t_hit = torch.where((t > 0) & (t < t_hit), t, t_hit)
        depth.append(t_hit)  # rays have z = 1, so t is the depth
        pose = torch.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation, centre
        poses.append(pose)
    return torch.stack(depth), k.expand(num_views, 3, 3).clone(), torch.stack(poses)


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_voxels(threads: int, repeats: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from odinseg.geometry import scatter_mean, unproject, voxelize

    depth, k, poses = _room_views(25, 240, 320)
    xyz, valid = unproject(depth, k, poses, stride=4)  # [25,60,80,3]
    xyz, valid = xyz.reshape(-1, 3), valid.reshape(-1)
    feats = torch.randn(xyz.shape[0], 256, generator=torch.Generator().manual_seed(0))
    index, num = voxelize(xyz, 0.02, valid)

    def unique_rows():
        keys = torch.round(xyz[valid].double() / 0.02).long()
        return torch.unique(keys, dim=0, return_inverse=True)

    def reduce_mean(values):
        expanded = index[valid][:, None].expand(-1, values.shape[1])
        return values.new_zeros(num, values.shape[1]).scatter_reduce(
            0, expanded, values[valid], "mean", include_self=False)

    leaf = feats.clone().requires_grad_(True)
    torch.testing.assert_close(scatter_mean(feats, index, num), reduce_mean(feats))
    row = {
        "points": int(xyz.shape[0]), "valid_points": int(valid.sum()), "voxels": num,
        "channels": 256,
        "unproject_s": _best(lambda: unproject(depth, k, poses, stride=4), repeats),
        "voxelize_s": _best(lambda: voxelize(xyz, 0.02, valid), repeats),
        "voxelize_unique_dim0_s": _best(unique_rows, repeats),
        "scatter_mean_s": _best(lambda: scatter_mean(feats, index, num), repeats),
        "scatter_reduce_mean_s": _best(lambda: reduce_mean(feats), repeats),
        "scatter_mean_fwd_bwd_s": _best(
            lambda: scatter_mean(leaf, index, num).sum().backward(), repeats),
        "scatter_reduce_mean_fwd_bwd_s": _best(
            lambda: reduce_mean(leaf).sum().backward(), repeats),
    }
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50000,200000,1000000",
                        help="comma-separated kNN point counts")
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS",
                                                                          2)))
    parser.add_argument("--brute-max-pairs", type=float, default=4e10,
                        help="above N*N pairs the reference runs on a query subset")
    parser.add_argument("--chunk-mib", type=int, default=128,
                        help="memory budget of one reference distance block")
    parser.add_argument("--skip-voxels", action="store_true")
    parser.add_argument("--repeats", type=int, default=5, help="voxel timings: best of")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]

    import torch

    knn_rows = bench_knn(sizes, args.k, args.threads, args.brute_max_pairs,
                         args.chunk_mib * 2**20)
    if knn_rows:
        print_knn_table(knn_rows, args.k, args.threads, torch.__version__)
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "threads": args.threads, "torch": torch.__version__},
               "memory_measure": "peak RSS (VmHWM after reset) minus RSS before, fresh process",
               "knn": knn_rows}
    if not args.skip_voxels:
        results["voxels"] = bench_voxels(args.threads, args.repeats)
        print_voxel_table(results["voxels"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0


def print_knn_table(knn_rows: list[dict], k: int, threads: int, version: str) -> None:
    print(f"\nkNN k={k}, {threads} threads, CPU (torch {version})")
    print(f"{'N':>9} {'backend':>8} {'time s':>8} {'peak MiB':>9} {'B/(N k)':>8} "
          f"{'brute s':>9} {'brute MiB':>9} {'speedup':>8} {'same sets':>9}")
    for r in knn_rows:
        mib = "n/a" if r["peak_extra_mib"] is None else f"{r['peak_extra_mib']:.0f}"
        per = "n/a" if r["bytes_per_neighbour"] is None else f"{r['bytes_per_neighbour']:.0f}"
        bmib = "n/a" if r["brute_peak_extra_mib"] is None else f"{r['brute_peak_extra_mib']:.0f}"
        star = "*" if r["brute_extrapolated"] else " "
        print(f"{r['n']:>9} {r['backend']:>8} {r['seconds']:>8.2f} {mib:>9} {per:>8} "
              f"{r['brute_seconds']:>8.1f}{star} {bmib:>9} {r['speedup']:>7.1f}x "
              f"{r['neighbour_sets_equal_to_brute']:>9.4f}")
    print("same sets: share of (up to 20k) queries whose neighbour set equals the float32 "
          "cdist reference's; ours equal the float64 brute force on every differing query: "
          + str(all(r["ours_match_float64_where_different"] for r in knn_rows)))
    if any(r["brute_extrapolated"] for r in knn_rows):
        print("* brute force timed on a query subset and extrapolated linearly "
              "(brute_measured_queries in the JSON)")


def print_voxel_table(vox: dict) -> None:
    print(f"\nvoxel pooling: {vox['points']} points ({vox['valid_points']} valid) -> "
          f"{vox['voxels']} voxels of 2 cm, {vox['channels']} channels")
    pairs = [("unproject (stride 4)", "unproject_s", None, ""),
             ("voxelize", "voxelize_s", "voxelize_unique_dim0_s", "unique(dim=0)"),
             ("scatter_mean fwd", "scatter_mean_s", "scatter_reduce_mean_s",
              "scatter_reduce mean"),
             ("scatter_mean fwd+bwd", "scatter_mean_fwd_bwd_s",
              "scatter_reduce_mean_fwd_bwd_s", "scatter_reduce mean")]
    print(f"{'op':>22} {'ours ms':>9} {'baseline ms':>12} {'ratio':>7}  baseline")
    for name, ours, base, label in pairs:
        if base is None:
            print(f"{name:>22} {vox[ours] * 1e3:>9.1f}")
            continue
        print(f"{name:>22} {vox[ours] * 1e3:>9.1f} {vox[base] * 1e3:>12.1f} "
              f"{vox[base] / vox[ours]:>6.1f}x  {label}")


if __name__ == "__main__":
    raise SystemExit(main())
