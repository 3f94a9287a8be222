"""``odinseg synth``: write a labelled synthetic dataset in the ScanNet layout."""

from __future__ import annotations

import argparse
import json

HELP = "write a labelled synthetic RGB-D dataset (procedural rooms) in ScanNet layout"

_SENSOR_FLAGS = (
    ("--no-depth-noise", "depth noise growing with distance", ("depth_noise", 0.0)),
    ("--no-depth-holes", "missing depth (grazing angles, depth edges, dropouts, range)",
     ("grazing_angle_deg", 90.0), ("edge_dropout", 0.0), ("dropout", 0.0), ("depth_range", None)),
    ("--no-color-noise", "per-pixel colour noise", ("color_noise", 0.0)),
    ("--no-exposure", "per-frame exposure and white-balance changes",
     ("exposure_jitter", 0.0), ("white_balance_jitter", 0.0)),
    ("--no-pose-noise", "per-frame error in the written poses", ("pose_noise_m", 0.0), ("pose_noise_deg", 0.0)),
    ("--no-pose-drift", "drift accumulating along the written poses",
     ("pose_drift_m", 0.0), ("pose_drift_deg", 0.0)),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--scenes", type=int, default=1, metavar="N", help="number of scenes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--frames", type=int, default=None, metavar="F",
                        help="views per scene (default 60; apartments 120: their close sweep needs "
                             "about twice the views for each object to be seen in several)")
    parser.add_argument("--frame-stride", type=int, default=1, metavar="S",
                        help="the path is walked in F*S steps and every S-th is written "
                             "(frame numbers 0, S, 2S, ...; default 1)")
    parser.add_argument("--height", type=int, default=240, metavar="H", help="image height (default 240)")
    parser.add_argument("--width", type=int, default=320, metavar="W", help="image width (default 320)")
    parser.add_argument("--workers", type=int, default=1, metavar="K",
                        help="scenes generated in parallel processes (default 1)")
    parser.add_argument("--spacing", type=float, default=0.02, metavar="M",
                        help="target point cloud spacing in metres (default 0.02)")
    parser.add_argument("--family", choices=("room", "apartment"), default="room",
                        help="scene family (default room): 'room' is one furnished room scanned along "
                             "a handheld loop; 'apartment' is 2-4 rooms joined by doorways, with "
                             "partitions and tall free-standing shelves, scanned along a close sweep "
                             "through the rooms with a narrow field of view, so that most objects are "
                             "never more than half visible in one frame (docs/synthetic.md#scene-families)")
    parser.add_argument("--fov", type=float, default=None, metavar="DEG",
                        help="horizontal field of view in degrees (default: ScanNet's intrinsics, "
                             "about 58, for rooms; 45 for apartments)")
    parser.add_argument("--room-size", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                        help="room side lengths in metres (default 3 8; apartments: each room's, "
                             "default 3.2 5)")
    parser.add_argument("--objects", type=int, nargs=2, default=None, metavar=("MIN", "MAX"),
                        help="labelled objects per room besides walls and floor (default 8 25; "
                             "apartments 5 10 per room)")
    parser.add_argument("--val-fraction", type=float, default=0.2,
                        help="share of scenes (the last ones) in splits/val.txt (default 0.2)")
    parser.add_argument("--test-fraction", type=float, default=0.0,
                        help="share of scenes (the last ones, after val) in splits/test.txt (default 0)")
    parser.add_argument("--balance", action="store_true",
                        help="class-balanced rooms: the six room types in turn, each room holding "
                             "every class its type can hold (class_counts.json counts them)")
    parser.add_argument("--min-per-class", type=int, default=0, metavar="M",
                        help="with --balance: refuse splits that cannot hold M instances of every "
                             "class (6 scenes per instance; default 0: no minimum)")
    parser.add_argument("--color-format", choices=("png", "jpg"), default="png",
                        help="colour image format (default png, lossless)")
    parser.add_argument("--ceiling", action="store_true", help="close the rooms with a ceiling (void label)")
    parser.add_argument("--no-clutter", action="store_true", help="no unlabelled small things on surfaces")
    parser.add_argument("--clean", action="store_true", help="perfect sensor: every effect below off")
    for flag, what, *_ in _SENSOR_FLAGS:
        parser.add_argument(flag, action="store_true", help=f"turn off {what}")
    parser.add_argument("--projector-shadow", type=float, default=0.0, metavar="B",
                        help="structured-light shadows: no depth where a projector B metres to the camera's "
                             "right cannot reach (Kinect v1: 0.075; default 0, off)")
    parser.add_argument("--registration-border", action="store_true",
                        help="no depth in the bands at the frame's edges, as Kinect depth registered to colour "
                             "(measured on the real frames in tests/fixtures; default off)")
    parser.add_argument("--surface-detail", action="store_true",
                        help="procedural surface detail: tiled, planked or speckled floors, books on shelves, "
                             "papers on desks, tables and counters, skirting boards, smooth light variation over "
                             "the room (colour only; default off)")
    parser.add_argument("--motion-blur", type=float, default=0.0, metavar="E",
                        help="motion blur along the camera's path: the shutter is open for the share E of the "
                             "step between consecutive poses (0.02: about 13 ms at ScanNet's 1.5 exported frames "
                             "per second; default 0, off)")
    parser.add_argument("--saturation", type=float, default=1.0, metavar="S",
                        help="saturation gain of the camera's colour processing (default 1, off)")
    parser.add_argument("--color-cast", type=float, default=0.0, metavar="C",
                        help="per-scene colour cast of imperfect auto white balance, mostly warm, strength C "
                             "(log gain up to C on red and -C on blue; default 0, off)")
    parser.add_argument("--jpeg-quality", type=int, default=0, metavar="Q",
                        help="JPEG-compress every colour frame at quality Q (1-100) before it is stored, even as "
                             "png (default 0, off)")
    parser.add_argument("--stats", action="store_true",
                        help="also write DIR/synth_stats.json with each scene's calibration numbers")
    parser.add_argument("--overwrite", action="store_true", help="replace scene folders that exist")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace):
    """The SynthConfig the command-line arguments describe (validated)."""
    from odinseg.data.synthetic import LayoutConfig, SensorConfig, SynthConfig
    from odinseg.data.synthetic.sensor import KINECT_REGISTRATION_BORDER
    from odinseg.errors import InputError

    sensor = SensorConfig.clean() if args.clean else SensorConfig()
    for flag, _, *settings in _SENSOR_FLAGS:
        if getattr(args, flag.lstrip("-").replace("-", "_")):
            for name, value in settings:
                setattr(sensor, name, value)
    shadow = float(getattr(args, "projector_shadow", 0.0))
    if not shadow >= 0:
        raise InputError(f"--projector-shadow: expected a baseline in metres >= 0, got {shadow}")
    sensor.projector_baseline_m = shadow
    if getattr(args, "registration_border", False):
        sensor.registration_border = KINECT_REGISTRATION_BORDER
    sensor.motion_blur = float(getattr(args, "motion_blur", 0.0))
    sensor.saturation = float(getattr(args, "saturation", 1.0))
    sensor.color_cast = float(getattr(args, "color_cast", 0.0))
    sensor.jpeg_quality = int(getattr(args, "jpeg_quality", 0))
    from odinseg.data.synthetic.apartment import ApartmentConfig

    family = getattr(args, "family", "room")
    room_size, objects = getattr(args, "room_size", None), getattr(args, "objects", None)
    apartment = ApartmentConfig()
    if family == "apartment":
        if room_size is not None:
            apartment.room_size = tuple(room_size)
        if objects is not None:
            apartment.objects_per_room = tuple(objects)
        room_size, objects = None, None
    layout = LayoutConfig(room_size=tuple(room_size or (3.0, 8.0)), min_objects=(objects or (8, 25))[0],
                          max_objects=(objects or (8, 25))[1], ceiling=args.ceiling, clutter=not args.no_clutter,
                          balance=args.balance)
    frames = args.frames if args.frames is not None else (120 if family == "apartment" else 60)
    config = SynthConfig(num_frames=frames, height=args.height, width=args.width,
                         frame_stride=args.frame_stride, point_spacing=args.spacing,
                         layout=layout, sensor=sensor, family=family, fov=getattr(args, "fov", None),
                         apartment=apartment, surface_detail=bool(getattr(args, "surface_detail", False)))
    config.validate()
    return config


def run(args: argparse.Namespace) -> int:
    import logging

    from odinseg.data.synthetic.dataset import write_dataset

    logging.basicConfig(level=logging.WARNING)
    config = config_from_args(args)
    out = write_dataset(args.out, args.scenes, args.seed, config, workers=args.workers,
                        color_format=args.color_format, val_fraction=args.val_fraction,
                        test_fraction=args.test_fraction, min_per_class=args.min_per_class,
                        stats=args.stats, overwrite=args.overwrite, progress=not args.no_progress)
    print(f"wrote {args.scenes} scene(s) to {out}")
    print(class_count_table(json.loads((out / "class_counts.json").read_text(encoding="utf-8"))))
    return 0


def class_count_table(record: dict) -> str:
    """Instances per class (rows) and split (columns), as class_counts.json holds them."""
    splits = record["splits"]
    names = list(next(iter(splits.values()))["instances"])
    width = max(len(n) for n in names)
    head = f"{'instances':<{width}} " + " ".join(f"{s:>6}" for s in splits)
    rows = [head, f"{'scenes':<{width}} " + " ".join(f"{v['scenes']:>6}" for v in splits.values())]
    for name in names:
        rows.append(f"{name:<{width}} " + " ".join(f"{v['instances'][name]:>6}" for v in splits.values()))
    for split, classes in record.get("below_minimum", {}).items():
        rows.append(f"below the minimum of {record['min_per_class']} in {split}: {', '.join(classes)}")
    return "\n".join(rows)
