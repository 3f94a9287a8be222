"""Inference benchmark: ``odinseg segment`` end to end, ODIN-R50 against its backbone, and the
stream's memory and time against the number of frames.

    python benchmarks/inference.py [--parts segment r50 stream] [--against DIR] [--json OUT]
        segment: [--scenes redwood tum sun synth] [--segment-threads 1] [--repeats 1]
        stream:  [--scan new-area|loop] [--frames 60 240 480] [--model shipped|random]
                 [--baseline 60] [--interleaved] [--size 240 320] [--threads 2]

``--against DIR``: every part runs again with the odinseg package of DIR (e.g. the commit
before a change: ``git worktree add /tmp/base HEAD~1``, or ``git archive HEAD~1 | tar -x -C
/tmp/base``), each in its own process, for a before/after table from one run on one machine.

**segment** (``--parts segment``): ``python -m odinseg segment SCENE --out OUT`` with the
shipped model, a fresh process per run as a user would start it, on the real frames of the
test suite (``tests/fixtures/captures``: the five 640x480 Redwood / ICL-NUIM frames, one TUM
RGB-D Kinect frame, one SUN RGB-D frame; sensor-cloud targets) and on a 25-view 240x320
synthetic room (``odinseg synth --seed 0``, its mesh vertices as targets, written once into
``--work``). The child wraps the pipeline's functions (``STAGES``; a name a version lacks is
reported as not timed) with timers and reports each stage's own wall and CPU time (a nested
stage's time is taken out of its parent's): start-up (the interpreter, torch and the odinseg
modules imported before ``main``), reading, loading the model, preparation (re-centring, the
pass over the depth: sensor cloud, pixel -> point map, floor), targets (normals,
superpoints), resizing the views, the model (minus the transfer and the decoding), the
sensor-to-target transfer inside the model, postprocess (decoding, merging passes), writing
the outputs, the exit (the interpreter's teardown, or its absence); "other" is the rest
(printing, glue). Totals and peak memory are the child's own resource usage (``os.wait4``),
wall from start to exit. The children read and write bytecode (``__pycache__``) as an
installed package does, even where PYTHONDONTWRITEBYTECODE is set. With ``--against``
each scene runs ours and theirs in turn (``--repeats`` times, the minimum CPU kept) and the
outputs are compared: the same instances means the same labels, ScanNet mask files equal
bit for bit, scores within 1e-5, and the same semantic labels.

**r50** (``--parts r50``): ODIN-R50's forward over 25 views at 240x320 against its backbone,
measured by ``benchmarks/model.py --backbone-ratio`` (a subprocess; with ``--against`` it runs the
other code root in its own process too); this file prints its rows.

**stream** (``--parts stream``): frames of an analytic box room, depth by exact ray casting,
random colours.

- ``--scan new-area`` (default): an 8 x 6 x 2.6 m room seen by a camera that walks one
  480-frame loop round its centre looking out at the walls and floor, so every stretch of
  frames maps area no earlier frame saw (the 60 / 240 / 480-frame maps hold about 1/8, 1/2
  and all of the room).
- ``--scan loop``: a 5 x 4 m room, a 120-frame loop walked round and round with a small
  height bob: the map stops growing after the first loop while the frames keep coming.

Model: ``--model shipped`` (default; the shipped checkpoint with its inference.yaml) or a
randomly initialised ``odin_tiny`` (weights change neither memory nor time).

- ours: one process feeds the frames one at a time to ``StreamingSegmenter`` and prints, at
  each ``--frames`` checkpoint, peak resident memory (VmHWM, which covers torch's
  allocations; tracemalloc would only see Python objects), current RSS, the stream's own
  tensors (``state_bytes``), map points and instances, keyframes, passes, cumulative wall and
  CPU time (the process's; steadier than wall time on shared cores), keyframes per second
  of each, and the per-frame latency of ``add_frame`` (median, 95th percentile, max; a
  frame that triggers a model pass pays for it).
- ``--against DIR``: the same stream run again with the odinseg package of DIR (e.g. a
  worktree of the commit before a change: ``git worktree add /tmp/base HEAD~1``), in its own
  process, for a before/after table from one run on one machine.
- one pass: ``Segmenter.segment_scene`` with every view in one model pass
  (``views_per_pass = V``, what the official code does and what runs out of memory on long
  scans), each V in a fresh process (the scene held in memory, as that path needs).
- interleaved (``--interleaved``): the multi-pass default (30 views per pass) at the largest
  baseline V.

Cost: a few minutes per stream on two cores (measured figures and load:
docs/outputs.md#long-scans-and-streaming); the segment part about 2 minutes of CPU for the
four scenes with ``--against`` (docs/performance.md#odinseg-segment-end-to-end).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

SCANS = {  # room size (m), frames per loop, loop radii (m), eye height (m), height bob (m)
    "loop": ((5.0, 4.0, 2.6), 120, (1.2, 0.9), 1.5, 0.05),
    "new-area": ((8.0, 6.0, 2.6), 480, (2.4, 1.6), 1.5, 0.0),
}


def _status_kb(key: str) -> int:
    return next(int(line.split()[1]) for line in Path("/proc/self/status").read_text().splitlines()
                if line.startswith(key + ":"))


def room_frames(num_frames: int, height: int, width: int, scan: str = "loop"):
    """Yields (rgb [3,H,W] uint8, depth [H,W] float32, K [3,3], cam_to_world [4,4]) numpy."""
    import numpy as np

    from odinseg.data.synthetic import scannet_intrinsics

    size, frames_per_loop, (rx, ry), eye_height, bob = SCANS[scan]
    room = np.array([[0.0, 0.0, 0.0], size])
    centre = room[1, :2] / 2
    K = scannet_intrinsics(height, width)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((height, width))], -1)
    rng = np.random.default_rng(0)
    for i in range(num_frames):
        angle = 2 * math.pi * i / frames_per_loop
        eye = np.array([centre[0] + rx * math.cos(angle), centre[1] + ry * math.sin(angle),
                        eye_height + bob * math.sin(7 * angle + i // frames_per_loop)])
        forward = np.array([math.cos(angle + 1.9), math.sin(angle + 1.9), -0.35])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
        pose[:3, 3] = eye
        d = rays @ pose[:3, :3].T
        with np.errstate(divide="ignore"):
            t = np.where(np.abs(d) > 1e-12, (np.where(d > 0, room[1], room[0]) - eye) / d, np.inf)
        depth = (t.min(-1) + rng.normal(0, 0.002, (height, width))).astype(np.float32)
        rgb = rng.integers(0, 256, (3, height, width), dtype=np.uint8)
        yield rgb, depth, K.astype(np.float32), pose.astype(np.float32)


def _segmenter(views_per_pass: int = 30, model: str = "random"):
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(int(os.environ.get("ODINSEG_BENCH_THREADS", "2")))
    if model == "shipped":
        from odinseg.inference.api import load_model

        return load_model(views_per_pass=views_per_pass)
    from odinseg.data.classes import scannet20
    from odinseg.inference.api import Segmenter, SegmenterConfig
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import odin_tiny

    return Segmenter(ODIN(odin_tiny()), scannet20(),
                     config=SegmenterConfig(views_per_pass=views_per_pass, short_edge=None))


def measure_stream(checkpoints: list[int], height: int, width: int, scan: str = "loop",
                   model: str = "random") -> list[dict]:
    """In a child process: stream max(checkpoints) frames, one row per checkpoint."""
    import numpy as np

    from odinseg.inference.streaming import StreamingSegmenter

    stream = StreamingSegmenter(_segmenter(model=model))
    rows = []
    seconds = cpu_seconds = 0.0  # in the stream only, not in rendering the frames
    latencies = []
    wanted = sorted(set(checkpoints))
    for i, frame in enumerate(room_frames(wanted[-1], height, width, scan)):
        start, cpu_start = time.perf_counter(), time.process_time()
        stream.add_frame(*frame, frame_id=i)
        if i + 1 in wanted:
            result = stream.instances()
        latencies.append(time.perf_counter() - start)
        seconds += latencies[-1]
        cpu_seconds += time.process_time() - cpu_start
        if i + 1 in wanted:
            ms = np.array(latencies) * 1000
            rows.append({"frames": i + 1, "seconds": seconds, "cpu_seconds": cpu_seconds,
                         "peak_mb": _status_kb("VmHWM") / 1024, "rss_mb": _status_kb("VmRSS") / 1024,
                         "state_mb": stream.state_bytes() / 2**20, "keyframes": stream.num_keyframes,
                         "passes": stream.num_updates, "map_points": result.num_points,
                         "instances": result.num_instances, "keyframes_per_s": stream.num_keyframes / seconds,
                         "latency_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                                        "max": float(ms.max())}})
    return rows


def measure_batch(num_views: int, views_per_pass: int, height: int, width: int, scan: str = "loop",
                  model: str = "random") -> dict:
    """In a child process: the whole scene through segment_scene."""
    import numpy as np
    import torch

    from odinseg.data.scene import Scene

    frames = list(room_frames(num_views, height, width, scan))
    scene = Scene(*(torch.from_numpy(np.stack([f[j] for f in frames])) for j in range(4)), scene_id="room")
    segmenter = _segmenter(views_per_pass, model)
    start = time.perf_counter()
    result = segmenter.segment_scene(scene)
    return {"frames": num_views, "views_per_pass": views_per_pass, "seconds": time.perf_counter() - start,
            "peak_mb": _status_kb("VmHWM") / 1024, "map_points": result.num_points}


def _child(call: str, code_root: Path | None = None):
    """Run ``inference.<call>`` in a fresh process, importing odinseg from ``code_root`` (default:
    this checkout)."""
    root = Path(code_root or Path(__file__).parents[1]).resolve()
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"sys.path.insert(0, {str(root)!r}); import inference; "
            f"print(json.dumps(inference.{call}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(root)})
    if done.returncode:
        raise SystemExit(f"benchmark child failed: {done.stderr.strip().splitlines()[-1]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------- segment end to end

CAPTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "captures"
REAL_SCENES = {"redwood": CAPTURES / "open3d_redwood_livingroom1",
               "tum": CAPTURES / "open3d_tum_freiburg3_long_office_household",
               "sun": CAPTURES / "open3d_sun_rgbd_sample"}
SYNTH_OPTIONS = ["--scenes", "1", "--seed", "0", "--frames", "25", "--height", "240", "--width", "320"]
# stage -> the functions timed as it: (module, attribute, modules that bind the name at import)
STAGES = {
    "read": [("odinseg.data.formats", "read_scene", ())],
    "load model": [("odinseg.inference.api", "load_model", ())],
    "prepare": [("odinseg.inference.api", "Segmenter.prepare_scene", ())],
    "targets": [("odinseg.inference.api", "Segmenter.prepare_targets", ())],
    "resize views": [("odinseg.inference.api", "Segmenter._model_views", ())],
    "model": [("odinseg.inference.api", "Segmenter._run_pass", ())],
    "transfer": [("odinseg.model.target", "transfer_to_targets", ("odinseg.model.odin",))],
    "postprocess": [("odinseg.model.postprocess", "decode_scene", ()),
                    ("odinseg.inference.api", "_merge_passes", ())],
    "write": [("odinseg.inference.outputs", "write_scene_outputs", ())],
}


def timed_segment(argv: list[str], report: str) -> None:
    """In a fresh process: ``odinseg segment argv`` with every ``STAGES`` function timed; writes
    {stage: [wall s, CPU s]} (each stage's own time) and the start-up cost to ``report``."""
    import functools
    import importlib

    startup = [time.time(), time.process_time()]
    totals: dict[str, list[float]] = {}
    stack: list[list[float]] = []  # per open stage: [wall, CPU] spent in stages nested inside it

    def timer(name, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            wall, cpu = time.perf_counter(), time.process_time()
            stack.append([0.0, 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                inner = stack.pop()
                own = totals.setdefault(name, [0.0, 0.0])
                own[0] += wall - inner[0]
                own[1] += cpu - inner[1]
                if stack:
                    stack[-1][0] += wall
                    stack[-1][1] += cpu
        return timed

    missing = []
    for name, targets in STAGES.items():
        for module_name, attribute, bound_in in targets:
            owner = importlib.import_module(module_name)
            *path, leaf = attribute.split(".")
            for part in path:
                owner = getattr(owner, part)
            if not hasattr(owner, leaf):
                missing.append(f"{module_name}.{attribute}")
                continue
            wrapped = timer(name, getattr(owner, leaf))
            setattr(owner, leaf, wrapped)
            for other in bound_in:
                setattr(importlib.import_module(other), leaf, wrapped)
    from odinseg.cli import main

    startup = [time.time() - startup[0], time.process_time()]  # CPU from the process's start

    def finish(code: int) -> None:
        Path(report).write_text(json.dumps({"code": code, "stages": totals, "startup": startup,
                                            "end": [time.time(), time.process_time()], "not_timed": missing}))

    end_process = os._exit  # a command may end the process itself (odinseg.cli.main, FAST_EXIT)
    os._exit = lambda code: (finish(code), end_process(code))
    sys.argv = ["odinseg", "segment", *argv]  # main() as the console script calls it
    finish(main())


def _bytecode_env() -> dict:
    """The environment of a timed child: bytecode read and written (``__pycache__``, which git
    ignores) as an installed package has it, even where PYTHONDONTWRITEBYTECODE is set;
    otherwise every run would compile odinseg's modules from source."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _compile(code_root: Path) -> None:
    """Byte-compile the odinseg package of ``code_root`` (and this file) before the timed runs."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(code_root.resolve() / "odinseg"),
                    str(Path(__file__).resolve())], check=True, capture_output=True, env=_bytecode_env())


def _run_segment(scene: Path, out: Path, code_root: Path, threads: int) -> dict:
    """One ``odinseg segment`` in a fresh process (the odinseg of ``code_root``): totals from
    the child's resource usage, stages from its report."""
    report = out.with_suffix(".timing.json")
    root = code_root.resolve()
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); sys.path.insert(0, {str(root)!r}); "
            f"import inference; inference.timed_segment(sys.argv[1:-1], sys.argv[-1])")
    argv = [str(scene), "--out", str(out), "--overwrite", str(report)]
    env = {**_bytecode_env(), "PYTHONPATH": str(root), "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads)}
    log = out.with_suffix(".log")
    with open(log, "w") as printed:
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-W", "ignore", "-c", code, *argv], stdout=printed,
                                 stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(child.pid, 0)  # this child's own resource usage
        wall, end = time.perf_counter() - start, time.time()
    child.returncode = os.waitstatus_to_exitcode(status)  # reaped by wait4: Popen must not wait again
    if child.returncode:
        raise SystemExit(f"segment {scene} with {root} failed: {(log.read_text().strip().splitlines() or ['?'])[-1]}")
    cpu = usage.ru_utime + usage.ru_stime
    timing = json.loads(report.read_text())
    stages = {"start-up": timing["startup"], **timing["stages"]}
    stages["exit"] = [end - timing["end"][0], cpu - timing["end"][1]]  # interpreter teardown
    stages["other"] = [wall - sum(w for w, _ in stages.values()), cpu - sum(c for _, c in stages.values())]
    return {"wall_s": wall, "cpu_s": cpu, "peak_mb": usage.ru_maxrss / 1024, "stages": stages,
            "not_timed": timing["not_timed"]}


def _scannet_outputs(out: Path) -> dict:
    """The instances of an ``odinseg segment`` output folder: labels, scores, masks [K,M] bool
    (from the ScanNet mask files), semantic labels [M]."""
    import numpy as np

    predictions = json.loads((out / "predictions.json").read_text())
    scene = predictions["scene_id"]
    rows = [line.split() for line in (out / "scannet" / "instance" / f"{scene}.txt").read_text().splitlines()]

    def digits(path: Path):  # one 0/1 (or label id) per line
        return np.array(path.read_text().split(), dtype=np.int64)

    masks = np.stack([digits(out / "scannet" / "instance" / row[0]) for row in rows]) == 1 if rows else None
    return {"labels": [int(row[1]) for row in rows], "scores": np.array([float(row[2]) for row in rows]),
            "masks": masks, "semantic": digits(out / "scannet" / "semantic" / f"{scene}.txt"),
            "num_points": predictions["num_points"]}


def same_instances(ours: Path, theirs: Path, score_tolerance: float = 1e-5) -> str:
    """"same" when two segment outputs hold the same instances (labels, masks bit for bit,
    scores within ``score_tolerance``, semantic labels), else what differs."""
    import numpy as np

    a, b = _scannet_outputs(ours), _scannet_outputs(theirs)
    if a["num_points"] != b["num_points"]:
        return f"target points differ ({a['num_points']} vs {b['num_points']})"
    if a["labels"] != b["labels"]:
        return f"labels differ ({len(a['labels'])} vs {len(b['labels'])} instances)"
    if a["masks"] is not None and not np.array_equal(a["masks"], b["masks"]):
        changed = int((a["masks"] != b["masks"]).any(1).sum())
        return f"{changed} of {len(a['labels'])} masks differ"
    if a["scores"].size and np.abs(a["scores"] - b["scores"]).max() > score_tolerance:
        return f"scores differ by up to {np.abs(a['scores'] - b['scores']).max():.2g}"
    if not np.array_equal(a["semantic"], b["semantic"]):
        return f"semantic labels differ on {int((a['semantic'] != b['semantic']).sum())} points"
    return "same"


def segment_scenes(names: list[str], work: Path) -> dict[str, Path]:
    """Scene folders by name; ``synth`` is written into ``work`` once (this checkout's synth)."""
    scenes = {}
    for name in names:
        if name != "synth":
            scenes[name] = REAL_SCENES[name]
            continue
        folder = work / "synth_25x240x320"
        if not (folder / "scene0000_00").is_dir():
            subprocess.run([sys.executable, "-m", "odinseg", "synth", "--out", str(folder), *SYNTH_OPTIONS,
                            "--no-progress", "--overwrite"], check=True, capture_output=True,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
        scenes[name] = folder / "scene0000_00"
    return scenes


def measure_segment(names: list[str], work: Path, against: Path | None, threads: int, repeats: int) -> dict:
    """Every scene through ours (and ``against``), alternating, ``repeats`` times each; the
    run with the least CPU is kept."""
    roots = {"ours": Path(__file__).resolve().parents[1], **({"against": against} if against else {})}
    for root in roots.values():
        _compile(root)
    results = {}
    for name, scene in segment_scenes(names, work).items():
        runs = {}
        for _ in range(repeats):
            for which, root in roots.items():
                run = _run_segment(scene, work / f"{name}_{which}", root, threads)
                if which not in runs or run["cpu_s"] < runs[which]["cpu_s"]:
                    runs[which] = run
        row = dict(runs)
        predictions = json.loads((work / f"{name}_ours" / "predictions.json").read_text())
        row.update(views=predictions["num_views"], points=predictions["num_points"],
                   instances=len(predictions["instances"]))
        if against:
            row["same"] = same_instances(work / f"{name}_ours", work / f"{name}_against")
        results[name] = row
    return results


def _print_segment(results: dict, against: str | None, threads: int) -> None:
    print(f"odinseg segment end to end, shipped model, {threads} torch thread(s), a fresh process per run; "
          f"CPU s (wall s), load average {os.getloadavg()[0]:.1f}")
    header = f"{'scene':<8} {'views':>5} {'points':>7} {'inst':>4} | {'ours CPU':>8} {'(wall)':>7} {'peak MB':>7}"
    if against:
        header += f" | {'against':>8} {'(wall)':>7} {'peak MB':>7} | {'CPU ratio':>9} {'wall ratio':>10} | instances"
    print(header)
    for name, row in results.items():
        ours = row["ours"]
        line = (f"{name:<8} {row['views']:>5} {row['points']:>7} {row['instances']:>4} | {ours['cpu_s']:>8.2f} "
                f"({ours['wall_s']:>5.1f}) {ours['peak_mb']:>7.0f}")
        if against:
            theirs = row["against"]
            line += (f" | {theirs['cpu_s']:>8.2f} ({theirs['wall_s']:>5.1f}) {theirs['peak_mb']:>7.0f} | "
                     f"{ours['cpu_s'] / theirs['cpu_s']:>9.2f} "
                     f"{ours['wall_s'] / theirs['wall_s']:>10.2f} | {row['same']}")
        print(line)
    for name, row in results.items():
        print(f"{name}: stage CPU s (share)" + (" ours | against | ratio" if against else ""))
        stages = list(dict.fromkeys([*row["ours"]["stages"], *(row["against"]["stages"] if against else [])]))
        for stage in stages:
            ours = row["ours"]["stages"].get(stage, [0.0, 0.0])[1]
            line = f"  {stage:<13} {ours:>6.2f} ({100 * ours / row['ours']['cpu_s']:>4.1f}%)"
            if against:
                theirs = row["against"]["stages"].get(stage, [0.0, 0.0])[1]
                ratio = f"{ours / theirs:.2f}" if theirs > 0.005 else "-"
                line += f" | {theirs:>6.2f} ({100 * theirs / row['against']['cpu_s']:>4.1f}%) | {ratio:>5}"
            print(line)
        for which in ("ours", "against"):
            if row.get(which, {}).get("not_timed"):
                print(f"  {which}: not timed (absent in that version): {', '.join(row[which]['not_timed'])}")


# ---------------------------------------------------------------------------- R50 against its backbone


def measure_r50(against: Path | None) -> dict:
    """ODIN-R50 over 25 views at 240x320 against its backbone: ``benchmarks/model.py
    --backbone-ratio`` (each code root in its own process, one thread), its report as returned."""
    out = Path(os.environ.get("TMPDIR", "/tmp")) / f"odinseg_r50_{os.getpid()}.json"
    command = [sys.executable, str(Path(__file__).with_name("model.py")), "--backbone-ratio", "--preset", "odin_r50",
               "--ratio-views", "25", "--height", "240", "--width", "320", "--json", str(out)]
    if against:
        command += ["--against", str(against)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode:
        return {"error": (done.stderr.strip().splitlines() or ["?"])[-1]}
    report = json.loads(out.read_text())
    out.unlink()
    return report


def _print_r50(report: dict) -> None:
    print("ODIN-R50, 25 views at 240x320, forward against its backbone (benchmarks/model.py --backbone-ratio; "
          "process CPU seconds, one thread):")
    if "error" in report:
        print(f"  benchmarks/model.py failed: {report['error']}")
        return
    for which, row in report["runs"].items():
        cpu = row["cpu_s"]
        print(f"  {which}: backbone {cpu['backbone']:.2f} s, 3D forward {cpu['3d']:.2f} s (x{row['ratio_3d']:.2f}), "
              f"2D forward {cpu['2d']:.2f} s (x{row['ratio_2d']:.2f}); goal x3")


def _print_stream(title: str, rows: list[dict], one_pass: dict) -> None:
    print(title)
    print(f"{'frames':>6} | {'peak MB':>7} {'rss MB':>7} {'state MB':>8} {'map pts':>8} {'inst':>5} "
          f"{'kf':>4} {'passes':>6} {'s':>6} {'kf/s':>5} {'cpu s':>6} {'kf/cpu s':>8} {'ms/frame p50 p95 max':>21} | "
          f"{'one-pass peak MB':>16} {'s':>6}")
    for row in rows:
        base = one_pass.get(row["frames"])
        base_text = f"{base['peak_mb']:>16.0f} {base['seconds']:>6.1f}" if base else f"{'-':>16} {'-':>6}"
        latency = row.get("latency_ms")
        latency_text = (f"{latency['median']:>7.0f} {latency['p95']:>6.0f} {latency['max']:>6.0f}" if latency
                        else f"{'-':>21}")
        print(f"{row['frames']:>6} | {row['peak_mb']:>7.0f} {row['rss_mb']:>7.0f} {row['state_mb']:>8.1f} "
              f"{row['map_points']:>8} {row['instances']:>5} {row['keyframes']:>4} {row['passes']:>6} "
              f"{row['seconds']:>6.1f} {row['keyframes'] / row['seconds']:>5.2f} {row['cpu_seconds']:>6.1f} "
              f"{row['keyframes'] / row['cpu_seconds']:>8.2f} {latency_text} | {base_text}")
    first, last = rows[0], rows[-1]
    print(f"  peak memory x{last['peak_mb'] / first['peak_mb']:.2f}, state x{last['state_mb'] / first['state_mb']:.2f}, "
          f"map points x{last['map_points'] / first['map_points']:.2f}, time per keyframe "
          f"x{(last['seconds'] / last['keyframes']) / (first['seconds'] / first['keyframes']):.2f} "
          f"(CPU x{(last['cpu_seconds'] / last['keyframes']) / (first['cpu_seconds'] / first['keyframes']):.2f}) "
          f"from {first['frames']} to {last['frames']} frames")


def _print_streams(args, ours: list[dict], against: list[dict] | None, one_pass: dict,
                   interleaved: dict | None) -> None:
    height, width = args.size
    print(f"{height}x{width} frames, scan {args.scan}, model {args.model}, {platform.machine()}, "
          f"{os.cpu_count()} cores, torch threads {args.threads}, load average {os.getloadavg()[0]:.1f}")
    _print_stream("ours:", ours, one_pass)
    if against:
        _print_stream(f"against {args.against}:", against, {})
    for n, base in one_pass.items():
        if n not in {r["frames"] for r in ours}:
            print(f"one pass, {n} frames: {base['peak_mb']:.0f} MB peak, {base['seconds']:.1f} s")
    if interleaved:
        print(f"interleaved passes of 30 views, {interleaved['frames']} frames: "
              f"{interleaved['peak_mb']:.0f} MB peak, {interleaved['seconds']:.1f} s")
    if len(one_pass) > 1:
        low, high = min(one_pass), max(one_pass)
        print(f"one pass: peak memory x{one_pass[high]['peak_mb'] / one_pass[low]['peak_mb']:.2f} "
              f"from {low} to {high} frames")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", choices=("segment", "r50", "stream"), default=["segment", "r50", "stream"],
                        help="what to measure (default all three)")
    parser.add_argument("--against", default=None, metavar="DIR",
                        help="also run every part with the odinseg package of DIR (a checkout of an earlier commit)")
    parser.add_argument("--scenes", nargs="+", choices=(*REAL_SCENES, "synth"), default=[*REAL_SCENES, "synth"],
                        help="segment: the scenes (default all)")
    parser.add_argument("--segment-threads", type=int, default=1,
                        help="segment and r50: torch threads per run (default 1: process CPU time stays "
                             "meaningful on shared cores)")
    parser.add_argument("--repeats", type=int, default=1, help="segment: runs per scene and code (the least CPU kept)")
    parser.add_argument("--work", default=None, metavar="DIR",
                        help="segment: where the synthetic scene and the outputs go (default: a temporary folder)")
    parser.add_argument("--scan", choices=sorted(SCANS), default="new-area")
    parser.add_argument("--frames", type=int, nargs="+", default=[60, 240, 480])
    parser.add_argument("--model", choices=("shipped", "random"), default="shipped")
    parser.add_argument("--baseline", type=int, nargs="*", default=[],
                        help="stream: frame counts for the one-pass baseline (it grows with the frames)")
    parser.add_argument("--interleaved", action="store_true",
                        help="stream: also run the 30-views-per-pass default at the largest baseline count")
    parser.add_argument("--size", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    parser.add_argument("--threads", type=int, default=2,
                        help="stream: torch threads (default 2; on cores other jobs keep busy, 1 avoids the stalls "
                             "of a second thread waiting for a busy core)")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    against = Path(args.against) if args.against else None
    report: dict = {"machine": platform.platform(), "cores": os.cpu_count(), "against": args.against}
    if "segment" in args.parts:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="odinseg_segment_bench_") as scratch:
            work = Path(args.work or scratch)
            work.mkdir(parents=True, exist_ok=True)
            report["segment"] = measure_segment(args.scenes, work, against, args.segment_threads, args.repeats)
        report["segment_load_average"] = os.getloadavg()[0]
        _print_segment(report["segment"], args.against, args.segment_threads)
    if "r50" in args.parts:
        report["r50"] = measure_r50(against)
        _print_r50(report["r50"])
    if "stream" in args.parts:
        os.environ["ODINSEG_BENCH_THREADS"] = str(args.threads)
        height, width = args.size
        options = f"{height}, {width}, {args.scan!r}, {args.model!r}"
        ours = _child(f"measure_stream({sorted(set(args.frames))}, {options})")
        theirs = _child(f"measure_stream({sorted(set(args.frames))}, {options})", against) if against else None
        one_pass = {n: _child(f"measure_batch({n}, {n}, {options})") for n in args.baseline}
        interleaved = _child(f"measure_batch({max(args.baseline)}, 30, {options})") \
            if args.baseline and args.interleaved else None
        _print_streams(args, ours, theirs, one_pass, interleaved)
        report["stream"] = {"size": args.size, "scan": args.scan, "model": args.model, "ours": ours,
                            "against": theirs, "one_pass": list(one_pass.values()), "interleaved": interleaved}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
