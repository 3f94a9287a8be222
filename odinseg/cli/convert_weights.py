"""``odinseg convert-weights``: official checkpoints -> an odinseg checkpoint folder, once.

Reads the source safely (safetensors, ``torch.load(weights_only=True)``, or a numpy-only
unpickler for detectron2 ``.pkl`` files), converts with ``odinseg.model.convert`` and writes
``model.safetensors`` + ``config.yaml`` + ``classes.json`` (``--format backbone`` writes one
safetensors file for ``BackboneConfig.weights``). Prints what was loaded, missing, dropped.
A model converted from official ODIN weights gets ``token_mode: official`` in its config.yaml
(the official token, inpainting, padding and frame semantics; docs/model.md#token-modes-ours-and-the-official-semantics), so it
reproduces the official outputs; Mask2Former (2D) starting points keep our default. A
Mask2Former COCO checkpoint into ``--preset mask2former_r50`` or ``mask2former_swin_b`` (2D
only, COCO classes) is the official model itself. An open-vocabulary ODIN checkpoint (the joint
ScanNet + COCO model) needs ``--text-encoder FOLDER``, a local roberta-base folder; it becomes
the text class head with ODIN's prompt of ``--classes`` (scannet20 or coco). :func:`odinseg.checkpoint.convert_checkpoint` is the conversion
without the files.
"""

from __future__ import annotations

import argparse

HELP = "convert official ODIN / Mask2Former / ImageNet weights into odinseg weights"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from odinseg.checkpoint import CONVERT_CLASS_LISTS, CONVERT_FORMATS
    from odinseg.model.presets import preset_names

    parser.add_argument("source", help="official weights (.pkl, .pth, .pt, .bin, .safetensors)")
    parser.add_argument("output", help="checkpoint folder to write (a .safetensors file for --format backbone)")
    parser.add_argument("--format", choices=CONVERT_FORMATS, required=True,
                        help="odin: official ODIN checkpoint; mask2former: Mask2Former COCO checkpoint; "
                             "backbone: torchvision / detectron2 ResNet, Swin or MobileNetV2 weights")
    parser.add_argument("--preset", choices=preset_names(), default="odin_r50",
                        help="our model the weights go into (default odin_r50); mask2former_r50 and "
                             "mask2former_swin_b are Mask2Former's 2D-only COCO models")
    parser.add_argument("--backbone", default=None,
                        help="with --format backbone: backbone name (default: the preset's)")
    parser.add_argument("--classes", choices=CONVERT_CLASS_LISTS, default=None,
                        help="class list of the written model (default: coco for the mask2former presets, else "
                             "scannet20); for --format odin also ODIN's class order (matterport3d: the "
                             "160-class head, s3dis: 13, ai2thor: 117)")
    parser.add_argument("--text-encoder", default=None, metavar="FOLDER",
                        help="for an open-vocabulary ODIN checkpoint (the joint ScanNet + COCO model): a local "
                             "roberta-base folder (transformers layout: config, tokenizer, weights; never "
                             "downloaded), checked against the checkpoint's frozen copy")
    parser.add_argument("--allow-missing", action="store_true",
                        help="keep the initial values (seed 0) of our weights the source lacks, e.g. the "
                             "3D layers when starting from a Mask2Former checkpoint")


def _print_report(report) -> None:
    for category in ("loaded", "missing", "unexpected", "mismatched", "dropped"):
        print(f"{category}: {len(getattr(report, category))}")


def run(args: argparse.Namespace) -> int:
    import torch

    from odinseg.checkpoint import check_conversion, convert_checkpoint, save_model
    from odinseg.model import convert
    from odinseg.model.backbone import BackboneConfig, build_backbone
    from odinseg.model.presets import build_preset

    source = convert.load_weights_file(args.source)
    if args.format == "backbone":
        from safetensors.torch import save_file

        config = build_preset(args.preset)
        name = args.backbone or config.backbone.name
        torch.manual_seed(0)
        model = build_backbone(BackboneConfig(name=name, norm=config.backbone.norm))
        state, report = convert.convert_backbone(source, model)
        allowed: tuple[str, ...] = getattr(model, "segmentation_only_prefixes", ())
        check_conversion(report, name=args.source, preset=args.preset, fmt=args.format,
                      allowed=("",) if args.allow_missing else allowed, allow_missing=args.allow_missing)
        own = model.state_dict()
        model.load_state_dict({**{k: own[k] for k in own if k not in state}, **state})
        _print_report(report)
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, args.output)
    else:
        model, config, class_list, report = convert_checkpoint(
            source, fmt=args.format, preset=args.preset, classes=args.classes,
            allow_missing=args.allow_missing, name=args.source, text_encoder=args.text_encoder)
        _print_report(report)
        save_model(model, config, class_list, args.output)
    print(f"wrote {args.output}")
    return 0
