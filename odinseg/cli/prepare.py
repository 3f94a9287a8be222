"""``odinseg prepare DATASET RAW OUT``: convert a raw dataset release into the layout training
and evaluation read (``odinseg.data.prepare.<dataset>``), as the official ODIN code prepares it."""

from __future__ import annotations

import argparse

HELP = "convert a raw dataset release (ScanNet, Matterport3D, S3DIS, AI2THOR) into the layout odinseg reads"
DATASETS = ("scannet", "matterport3d", "s3dis", "ai2thor")
# dataset -> (default frame skip, default (H, W) or None where the release's size is kept)
DEFAULTS = {"scannet": (20, (480, 640)), "matterport3d": (1, (512, 640)), "s3dis": (1, (256, 256)),
            "ai2thor": (1, None)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", choices=DATASETS, help="which release RAW is")
    parser.add_argument("raw", help="the raw release: scannet: the folder with scans/ and the label tsv; "
                                    "matterport3d: v1/scans/<house>/*.zip; s3dis: Stanford3dDataset_v1.2/ beside "
                                    "the 2D-3D-S area_<N>/ folders; ai2thor: the official scene_<n>/ frames")
    parser.add_argument("out", help="output folder (rerun to resume: finished scenes are skipped)")
    parser.add_argument("--workers", type=int, default=1, help="scenes prepared in parallel (default 1)")
    parser.add_argument("--frame-skip", type=int, default=None,
                        help="keep every N-th frame (default: the official export's, 20 for scannet, else 1)")
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="size of the written frames (default: the official one, scannet 480 640, "
                             "matterport3d 512 640, s3dis 256 256; ai2thor keeps its frames)")
    parser.add_argument("--label-tsv", default=None,
                        help="scannet: scannetv2-labels.combined.tsv (default: RAW/scannetv2-labels.combined.tsv)")


def run(args: argparse.Namespace) -> int:
    from odinseg.errors import InputError

    skip, size = DEFAULTS[args.dataset]
    skip = skip if args.frame_skip is None else args.frame_skip
    size = size if args.image_size is None else tuple(args.image_size)
    if args.dataset != "scannet" and args.label_tsv is not None:
        raise InputError(f"--label-tsv: only for scannet (the {args.dataset} preparation writes its own)")
    if args.dataset == "scannet":
        from odinseg.data.prepare.scannet import PrepareOptions, prepare_scannet

        summary = prepare_scannet(args.raw, args.out, workers=args.workers, label_tsv=args.label_tsv,
                                  options=PrepareOptions(frame_skip=skip, image_size=size))
    elif args.dataset == "matterport3d":
        from odinseg.data.prepare.matterport3d import MatterportOptions, prepare_matterport3d

        summary = prepare_matterport3d(args.raw, args.out, workers=args.workers,
                                       options=MatterportOptions(frame_skip=skip, image_size=size))
    elif args.dataset == "s3dis":
        from odinseg.data.prepare.s3dis import S3DISOptions, prepare_s3dis

        summary = prepare_s3dis(args.raw, args.out, workers=args.workers,
                                options=S3DISOptions(frame_skip=skip, image_size=size))
    else:
        from odinseg.data.prepare.ai2thor import AI2THOROptions, prepare_ai2thor

        summary = prepare_ai2thor(args.raw, args.out, workers=args.workers, options=AI2THOROptions(frame_skip=skip, image_size=size))
    print(f"prepared {len(summary['prepared'])} scenes, skipped {len(summary['skipped'])} already "
          f"prepared, into {args.out}")
    unmatched = summary.get("without_frames", [])
    if unmatched:
        shown = ", ".join(unmatched[:10]) + (" ..." if len(unmatched) > 10 else "")
        print(f"{len(unmatched)} rooms / regions of the release have no frames and are not scenes: {shown}")
    return 0
