"""``odinseg coco-export``: the frames of ScanNet-layout scenes (label-filt / instance-filt) as a
COCO instances set (``OUT/images/*.png`` + ``OUT/instances.json``), e.g. the synthetic
benchmark's frames as the 2D set of joint 2D+3D training."""

from __future__ import annotations

import argparse

HELP = "export the labelled frames of ScanNet-layout scenes as a COCO instances dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="folder of scene folders (e.g. an `odinseg synth` output)")
    parser.add_argument("output", help="folder to write images/ and instances.json into")
    parser.add_argument("--split", default=None,
                        help="read the scene names from ROOT/splits/<split>.txt (default: every scene folder)")
    parser.add_argument("--frame-stride", type=int, default=10, help="every n-th frame (default 10)")
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="resize frames (default: the depth resolution)")
    parser.add_argument("--classes", choices=("scannet20", "scannet200"), default="scannet20",
                        help="label space: scannet20 (nyu40id labels) or scannet200 (raw category ids)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from odinseg.data import classes as class_lists
    from odinseg.data.coco import export_coco
    from odinseg.data.scannet import read_scannet_scene
    from odinseg.errors import InputError

    root = Path(args.root)
    if args.split is not None:
        split_file = root / "splits" / f"{args.split}.txt"
        if not split_file.is_file():
            raise InputError(f"--split: {str(split_file)!r} does not exist")
        names = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
    else:
        names = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "pose").is_dir()) \
            if root.is_dir() else []
    if not names:
        raise InputError(f"root: no scene folders in {str(root)!r}")
    if args.frame_stride < 1:
        raise InputError(f"--frame-stride: expected >= 1, got {args.frame_stride}")
    classes = getattr(class_lists, args.classes)()
    label_column = "id" if args.classes == "scannet200" else "nyu40id"
    tsv = root / "scannetv2-labels.combined.tsv"
    scenes = (read_scannet_scene(root / name, frame_stride=args.frame_stride, load_mesh=False,
                                 image_size=tuple(args.image_size) if args.image_size else None,
                                 label_tsv=tsv if tsv.is_file() else None, label_column=label_column)
              for name in tqdm(names, desc="coco-export", unit="scene"))
    path = export_coco(scenes, classes, args.output)
    print(f"wrote {path}")
    return 0
