"""``odinseg segment INPUT --out OUT``: 3D instances for a scene, 2D instances for an image.

INPUT is any capture :func:`odinseg.data.read_scene` reads (ScanNet layout, ``.sens``, the
plain layout, nerfstudio, TUM RGB-D, Replica, ARKitScenes, Record3D, ROS bags; see
:mod:`odinseg.data.formats`), or an image.
Everything is written into a temporary folder beside OUT and renamed into place at the end,
so OUT never holds half-written results. An open-vocabulary checkpoint segments the classes
named with ``--classes chair,table`` / ``--classes-file names.txt``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

HELP = "segment your own data: a capture (3D) or an image (2D)"
# every output is written and closed when run returns: the process may end without teardown
FAST_EXIT = True


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``segment`` and ``demo``."""
    parser.add_argument("--checkpoint", metavar="C", default=None,
                        help="checkpoint folder (model.safetensors, config.yaml, classes.json) or preset "
                             "name (random weights); default: the shipped model")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--short-edge", type=int, default=None, metavar="PX",
                        help="downscale views so the shorter edge has PX pixels before the model "
                             "(0 = native size; default: the checkpoint's inference.yaml, 120 for the "
                             "shipped model; a training checkpoint's data.image_size; else 240); the run "
                             "prints the size the model sees")
    parser.add_argument("--views-per-pass", type=int, default=None, metavar="N",
                        help="most views the model sees at once; longer scenes run in interleaved "
                             "passes that are merged (default 30; 0 = all views in one pass, the "
                             "paper's method, for benchmark numbers)")
    parser.add_argument("--min-score", type=float, default=0.5,
                        help="hide weaker instances in the pictures (PLY colours, overlays, viewer); "
                             "predictions.json and the ScanNet files keep all (default 0.5)")
    parser.add_argument("--max-overlays", type=int, default=30, metavar="N",
                        help="draw at most N frames into overlays/, evenly spaced (default 30)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    names = parser.add_mutually_exclusive_group()
    names.add_argument("--classes", metavar="NAMES", default=None,
                       help="open-vocabulary models only: the classes to segment, comma-separated "
                            "(e.g. 'chair,table,lamp'); default: the checkpoint's classes")
    names.add_argument("--classes-file", metavar="FILE", default=None,
                       help="like --classes, one class name per line (blank lines skipped)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT",
                        help="a capture (ScanNet layout, plain folder, .sens, nerfstudio transforms.json, "
                             "TUM RGB-D, Replica, ARKitScenes, Record3D .r3d, ROS bag) or an image file")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    parser.add_argument("--mode", choices=("auto", "2d", "3d"), default="auto",
                        help="auto: 2D for an image, 3D otherwise; 2d on a scene segments every frame alone")
    parser.add_argument("--stride", type=int, default=1, metavar="S", help="take every S-th frame (default 1)")
    parser.add_argument("--frames", type=int, default=None, metavar="N", help="use at most N frames")
    parser.add_argument("--depth-scale", type=float, default=None, metavar="U",
                        help="depth file units per metre (default: the format's own; for the ScanNet "
                             "and plain layouts 1000, millimetres, for 16-bit images and integer .npy, "
                             "and metres for float .npy / TIFF)")
    parser.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY",
                        help="pinhole intrinsics in pixels for captures that keep them outside their "
                             "folder (TUM, Replica); overrides a format's own")
    parser.add_argument("--reader-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a capture format's own option, repeatable (e.g. pose_topic=/slam/pose for "
                             "bags, min_confidence=1 for Record3D); VALUE is JSON or a string")
    parser.add_argument("--align-up", action=argparse.BooleanOptionalAction, default=None,
                        help="run the model with the estimated floor normal as +z and the floor at z = 0 "
                             "(what ScanNet-trained weights assume); outputs stay in the input frame. "
                             "Default: when the floor estimate is confident. --align-up: always (an error "
                             "without a confident floor); --no-align-up: never, and no floor estimate")
    parser.add_argument("--no-mesh", action="store_true",
                        help="ignore a scene folder's mesh: predict on the 2 cm sensor point cloud")
    parser.add_argument("--score-threshold", type=float, default=0.0,
                        help="drop instances scoring below this from every output (default 0: keep all)")
    add_model_arguments(parser)
    add_deployment_arguments(parser)


# ---------------------------------------------------------------- deployment and streaming (issue 18)


def add_deployment_arguments(parser: argparse.ArgumentParser) -> None:
    """3D options for robots and viewers; all off by default (benchmark files stay exact)."""
    group = parser.add_argument_group("deployment outputs (3D; off by default)")
    group.add_argument("--non-overlapping", action="store_true",
                       help="each point belongs to at most one instance (the highest-scoring)")
    group.add_argument("--min-points", type=int, default=0, metavar="N",
                       help="drop instances with fewer than N points (after --non-overlapping)")
    group.add_argument("--instance-plys", action="store_true", help="also write instances/<id>_<label>.ply")
    group.add_argument("--panoptic", action="store_true",
                       help="also write panoptic.txt (wall/floor/ceiling stuff + things scoring >= --min-score)")
    group.add_argument("--rerun", metavar="FILE.rrd", default=None,
                       help="also record the result for the rerun viewer (needs: pip install 'odinseg[rerun]')")
    group.add_argument("--stream", action="store_true",
                       help="long scans: keyframes + windowed passes merged into one map with persistent ids, on "
                            "the 2 cm sensor cloud (the model's memory follows the scanned area, not the "
                            "frame count)")


def deployment_config(args: argparse.Namespace):
    from odinseg.errors import InputError
    from odinseg.inference.outputs import OutputConfig

    if args.min_points < 0:
        raise InputError(f"--min-points: expected an integer >= 0, got {args.min_points}")
    if args.rerun is not None:
        from odinseg.inference.rerun_export import require_rerun

        if Path(args.rerun).resolve() == Path(args.out).resolve():
            raise InputError(f"--rerun: expected a file for the recording, got the output folder {args.rerun}")

        require_rerun("--rerun")
    return OutputConfig(min_points=args.min_points, non_overlapping=args.non_overlapping,
                        instance_plys=args.instance_plys, panoptic=args.panoptic,
                        panoptic_min_score=args.min_score)


def segment_stream(args: argparse.Namespace, source: Path, options: dict, staging: Path) -> list[str]:
    """``--stream``: frames go from the reader (:func:`odinseg.data.formats.iter_frames`) into
    the streaming map one at a time, so the capture is never held whole; the map stays in the
    input's frame (a floor estimate needs the whole scene)."""
    from odinseg.data.formats import iter_frames
    from odinseg.errors import InputError
    from odinseg.inference.outputs import write_scene_outputs
    from odinseg.inference.streaming import stream_frames, summarize_stream

    if args.align_up:
        raise InputError("--align-up: not with --stream (the floor is estimated on the whole scene; "
                         "the streaming map stays in the input's frame)")
    frames = iter_frames(source, load_mesh=False, **options)
    config = deployment_config(args)
    segmenter = load_segmenter(args, score_threshold=args.score_threshold)
    print(segmenter.describe_model_size(*frames.hw))
    result, stream = stream_frames(frames, segmenter, scene_id=frames.scene_id, progress=True)
    result = result.filter(args.score_threshold)
    # no ScanNet files: the map's points are not the mesh vertices `odinseg eval` scores
    write_scene_outputs(result, None, staging, min_score=args.min_score, max_overlays=args.max_overlays,
                        submission=False, config=config)
    deployed = result.deployable(min_points=config.min_points, non_overlapping=config.non_overlapping)
    lines = [*summarize_scene(deployed, args.min_score), summarize_stream(stream),
             f"targets: the stream's map, {result.num_points} points (2 cm voxels of the keyframes' depth)",
             "scannet/: not written (the map's points are not the mesh vertices `odinseg eval` scores; "
             "predictions.json and instances.ply hold the map)"]
    if args.rerun is not None:
        from odinseg.inference.rerun_export import write_rerun

        write_rerun(deployed, staged_path(args.rerun, args.out, staging), min_score=args.min_score)
        lines.append(f"rerun: {args.rerun}")
    return lines


def segment_3d(args: argparse.Namespace, segmenter, scene):
    """segment_scene in the frame the floor estimate chooses (printed first); the result in the
    input frame."""
    prepared = segmenter.prepare_scene(scene, align_up=args.align_up)
    for line in describe_frame(prepared.frame):
        print(line)
    return segmenter.segment_prepared(prepared, progress=True)


def describe_frame(frame) -> list[str]:
    """What a run prints about the frame it ran in: the floor estimate and whether it was used."""
    from odinseg.data.gravity import SKIPPED

    lines = [] if frame.floor is None else [frame.floor.describe()]
    if frame.aligned:
        lines.append("aligned: the model runs with the floor normal as +z and the floor at z = 0; the outputs "
                     "are in the input frame (predictions.json: frame)")
    elif frame.reason != SKIPPED:
        lines.append(f"floor: no confident estimate ({frame.reason}); the model runs in the input frame as "
                     "given, which ScanNet-trained weights expect z-up (--no-align-up skips the estimate)")
    return lines


def reader_arguments(args: argparse.Namespace) -> dict:
    """read_scene keywords from ``--intrinsics fx,fy,cx,cy``, ``--depth-scale``, ``--stride``,
    ``--frames`` and ``--reader-option KEY=VALUE`` (VALUE as JSON, else the string)."""
    import json

    from odinseg.errors import InputError

    intrinsics = None
    if args.intrinsics is not None:
        try:
            intrinsics = tuple(float(part) for part in args.intrinsics.replace(" ", "").split(","))
        except ValueError:
            intrinsics = ()
        if len(intrinsics) != 4:
            raise InputError(f"--intrinsics: expected four numbers fx,fy,cx,cy, got {args.intrinsics!r}")
    extra = {}
    for text in args.reader_option:
        key, sep, value = text.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--reader-option: expected KEY=VALUE, got {text!r}")
        try:
            extra[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            extra[key.strip()] = value
    return {"intrinsics": intrinsics, "depth_scale": args.depth_scale, "frame_stride": args.stride,
            "max_frames": args.frames, **extra}


@contextlib.contextmanager
def staged_output(out: str | Path, *, overwrite: bool) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``out``; on success it replaces ``out``, on any
    error it is removed (``out`` untouched)."""
    from odinseg.errors import InputError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(f"{out}: already exists and is not empty (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    umask = os.umask(0)  # mkdtemp makes 0700; OUT gets what mkdir would give it
    os.umask(umask)
    staging.chmod(0o777 & ~umask)
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        staging.rename(out)


def staged_path(path: str | Path, out: str | Path, staging: Path) -> Path:
    """Where to write a file the user asked for at ``path`` while outputs are staged: inside
    ``staging`` when ``path`` lies inside ``out`` (so it survives the replacement of
    ``out``), else ``path`` itself."""
    path = Path(path)
    try:
        inside = path.resolve().relative_to(Path(out).resolve())
    except ValueError:
        return path
    return staging / inside


def class_names_option(args: argparse.Namespace) -> list[str] | None:
    """The names of ``--classes`` / ``--classes-file`` (stripped), None when neither is given."""
    from odinseg.errors import InputError

    if args.classes is not None:
        return [name.strip() for name in args.classes.split(",")]
    if args.classes_file is None:
        return None
    try:
        lines = Path(args.classes_file).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"--classes-file: cannot read {args.classes_file} ({error})") from None
    return [line.strip() for line in lines if line.strip()]


def check_classes_option(args: argparse.Namespace, checkpoint) -> None:
    """--classes / --classes-file need an open-vocabulary checkpoint; checked before any input
    is read, so a long scene is not read in vain."""
    from odinseg.checkpoint import class_head_kind
    from odinseg.errors import InputError

    if args.classes is None and args.classes_file is None:
        return
    if class_head_kind(checkpoint) != "text":
        option = "--classes" if args.classes is not None else "--classes-file"
        raise InputError(f"{option}: checkpoint {checkpoint} has a closed-vocabulary class head; naming "
                         "classes needs a model trained with class_head.kind='text'")


def load_segmenter(args: argparse.Namespace, **extra):
    from odinseg.inference.api import load_model

    options = dict(extra)
    if args.short_edge is not None:
        options["short_edge"] = args.short_edge or None
    if args.views_per_pass is not None:
        options["views_per_pass"] = args.views_per_pass
    segmenter = load_model(args.checkpoint, device=args.device, class_names=class_names_option(args), **options)
    if args.short_edge is not None:
        segmenter.config_sources["short_edge"] = f"the option --short-edge {args.short_edge}"
    if args.views_per_pass is not None:
        segmenter.config_sources["views_per_pass"] = f"the option --views-per-pass {args.views_per_pass}"
    return segmenter


def summarize_scene(result, min_score: float, shown: int = 10) -> list[str]:
    """Lines describing a 3D result (the strongest instances first)."""
    strong = result.filter(min_score)
    counts = strong.assigned_counts().tolist()  # as instances.ply and the viewer count them
    lines = [f"{result.scene_id or 'scene'}: {result.num_views} views, {result.num_points} target points, "
             f"{strong.num_instances} instances scoring >= {min_score:g} "
             f"({result.num_instances} in predictions.json)"]
    if strong.num_instances:
        lines.append("   id label            score  points (each point to its best instance, as in "
                     "instances.ply and the viewer)")
    ids = strong.ids().tolist()  # the ids of predictions.json and instances.ply (a stream's persistent ones)
    for k, (name, score) in enumerate(zip(strong.label_names()[:shown], strong.scores.tolist())):
        lines.append(f"  {ids[k]:3d} {name:<16} {score:.2f}  {counts[k]} points")
    if strong.num_instances > shown:
        lines.append(f"  ... {strong.num_instances - shown} more")
    return lines


def describe_targets(scene, source: Path, kind: str, no_mesh: bool) -> str:
    """Which points the instances are predicted on: a scene folder's mesh or the sensor cloud."""
    from odinseg.data.scannet import MESH_SUFFIX, mesh_path

    if scene.points is not None:
        return f"targets: the {scene.points.shape[0]} vertices of {mesh_path(source, scene.scene_id)}"
    if no_mesh:
        why = "--no-mesh"
    elif kind == "scannet":
        why = f"no *{MESH_SUFFIX} in {source}"
    else:
        why = f"a {kind} input has no mesh"
    return f"targets: the sensor point cloud in 2 cm voxels ({why})"


def _segment_frames_2d(segmenter, images: list[tuple[str, object]], staging: Path, min_score: float) -> list[str]:
    """2D mode: every image on its own. images: (name, [H,W,3] uint8)."""
    from odinseg.inference.outputs import image_predictions, write_image_outputs, write_json
    from odinseg.inference.overlay import draw_instances, write_png

    if len(images) == 1:
        name, rgb = images[0]
        result = segmenter.segment_image(rgb)
        write_image_outputs(result, staging, name=name, min_score=min_score)
        strong = result.filter(min_score)
        return [f"{name}: {strong.num_instances} instances scoring >= {min_score:g} "
                f"({result.num_instances} in predictions.json)"]
    (staging / "overlays").mkdir()
    frames = []
    for name, rgb in images:
        result = segmenter.segment_image(rgb)
        captions = [f"{n} {s:.2f}" for n, s in zip(result.label_names(), result.scores.tolist())]
        drawn = draw_instances(result.rgb.permute(1, 2, 0).numpy(), result.instance_map(min_score).numpy(),
                               captions, num_instances=result.num_instances)
        write_png(staging / "overlays" / f"{name}.png", drawn)
        frames.append(image_predictions(result, name))
    write_json(staging / "predictions.json", {"mode": "2d", "frames": frames})
    return [f"{len(images)} frames segmented one by one in 2D"]


def run(args: argparse.Namespace) -> int:
    from odinseg.checkpoint import resolve_checkpoint
    from odinseg.data.formats import (
        detect_format,
        detect_format_or_none,
        read_color_frames,
        read_image,
        read_scene,
    )
    from odinseg.errors import InputError
    from odinseg.inference.outputs import write_scene_outputs

    check_classes_option(args, resolve_checkpoint(args.checkpoint))  # fails before any reading
    options = reader_arguments(args)
    source = Path(args.input)
    if args.mode == "2d" and source.is_dir() and (source / "color").is_dir():
        kind = detect_format_or_none(source) or "plain"  # 2D needs only color/ (no intrinsics.txt)
    else:
        kind = detect_format(source)
    mode = args.mode if args.mode != "auto" else ("2d" if kind == "image" else "3d")
    if args.stride < 1 or (args.frames is not None and args.frames < 1):
        raise InputError("--stride / --frames: expected integers >= 1")
    with staged_output(args.out, overwrite=args.overwrite) as staging:
        if mode == "2d":
            if kind == "image":
                images = [(source.name, read_image(source))]
            else:
                images = read_color_frames(source, **options)  # colour only where the layout allows
            segmenter = load_segmenter(args, score_threshold=args.score_threshold)
            print(segmenter.describe_model_size(*images[0][1].shape[:2]))
            lines = _segment_frames_2d(segmenter, images, staging, args.min_score)
        elif args.stream:
            lines = segment_stream(args, source, options, staging)
        else:
            scene = read_scene(source, load_mesh=not args.no_mesh, **options)
            config = deployment_config(args)
            segmenter = load_segmenter(args, score_threshold=args.score_threshold)
            print(segmenter.describe_model_size(scene.height, scene.width))
            try:
                result = segment_3d(args, segmenter, scene)
            except InputError as error:
                if str(error).startswith("align_up:"):
                    raise InputError(f"--align-up{str(error)[len('align_up'):]}") from None
                raise
            write_scene_outputs(result, scene.rgb, staging, min_score=args.min_score,
                                max_overlays=args.max_overlays, submission=bool(scene.scene_id), config=config)
            deployed = result.deployable(min_points=config.min_points, non_overlapping=config.non_overlapping)
            lines = [*summarize_scene(deployed, args.min_score), describe_targets(scene, source, kind, args.no_mesh)]
            if args.rerun is not None:
                from odinseg.inference.rerun_export import write_rerun

                write_rerun(deployed, staged_path(args.rerun, args.out, staging), scene=scene,
                            min_score=args.min_score)
                lines.append(f"rerun: {args.rerun}")
    print("\n".join(lines))
    out = Path(args.out)
    print(f"wrote {out}/: " + ", ".join(sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir())))
    if (out / "viewer.html").is_file():
        print(f"viewer: {(out / 'viewer.html').resolve()}")
    return 0
