"""``odinseg convert-weights``: official checkpoints -> an odinseg checkpoint folder, once.

Reads the source safely (safetensors, ``torch.load(weights_only=True)``, or a numpy-only
unpickler for detectron2 ``.pkl`` files), converts with ``odinseg.model.convert`` and writes
``model.safetensors`` + ``config.yaml`` + ``classes.json`` (``--format backbone`` writes one
safetensors file for ``BackboneConfig.weights``). Prints what was loaded, missing, dropped.
A model converted from official ODIN weights gets ``token_mode: official`` in its config.yaml
(the official token, inpainting, padding and frame semantics; docs/model.md#token-modes-ours-and-the-official-semantics), so it
reproduces the official outputs; Mask2Former (2D) starting points keep our default. A
Mask2Former COCO checkpoint into ``--preset mask2former_r50`` (2D only, COCO classes) is the
official model itself. :func:`convert_checkpoint` is the conversion without the files.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping

HELP = "convert official ODIN / Mask2Former / ImageNet weights into odinseg weights"
FORMATS = ("odin", "mask2former", "backbone")
PRESETS = ("odin_r50", "odin_swin_b", "odin_tiny", "mask2former_r50")
CLASS_LISTS = ("scannet20", "scannet200", "coco", "matterport3d", "s3dis", "ai2thor")
# the class list a preset gets without --classes
DEFAULT_CLASSES = {"mask2former_r50": "coco"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="official weights (.pkl, .pth, .pt, .bin, .safetensors)")
    parser.add_argument("output", help="checkpoint folder to write (a .safetensors file for --format backbone)")
    parser.add_argument("--format", choices=FORMATS, required=True,
                        help="odin: official ODIN checkpoint; mask2former: Mask2Former COCO checkpoint; "
                             "backbone: torchvision / detectron2 ResNet, Swin or MobileNetV2 weights")
    parser.add_argument("--preset", choices=PRESETS, default="odin_r50",
                        help="our model the weights go into (default odin_r50); mask2former_r50 is "
                             "Mask2Former's 2D-only COCO model")
    parser.add_argument("--backbone", default=None,
                        help="with --format backbone: backbone name (default: the preset's)")
    parser.add_argument("--classes", choices=CLASS_LISTS, default=None,
                        help="class list of the written model (default: coco for mask2former_r50, else "
                             "scannet20); for --format odin also ODIN's class order (matterport3d: the "
                             "160-class head, s3dis: 13, ai2thor: 117)")
    parser.add_argument("--allow-missing", action="store_true",
                        help="keep the initial values (seed 0) of our weights the source lacks, e.g. the "
                             "3D layers when starting from a Mask2Former checkpoint")


def _check_report(report, *, name: str, preset: str, fmt: str, allowed: tuple[str, ...],
                  allow_missing: bool) -> None:
    """InputError (one line, naming ``name``) unless the conversion fills the model."""
    from odinseg.errors import InputError

    if report.unexpected:
        raise InputError(f"{name}: keys that fit nothing of {preset} ({report.summary()}); "
                         f"is --format {fmt} right?")
    if any(not k.startswith(allowed) for k in report.missing):
        raise InputError(f"{name}: does not fill {preset} ({report.summary()}); "
                         "pass --allow-missing to keep initial values for missing weights")
    if report.mismatched and not allow_missing:
        raise InputError(f"{name}: shapes differ ({report.summary()}); "
                         "pass --allow-missing to keep initial values for them")


def convert_checkpoint(source: Mapping, *, fmt: str, preset: str, classes: str | None = None,
                       allow_missing: bool = False, name: str = "weights"):
    """What ``convert-weights --format odin|mask2former`` does before writing the folder.

    source: the official state dict (``odinseg.model.convert.load_weights_file``); fmt:
    "odin" or "mask2former"; preset: one of PRESETS; classes: one of CLASS_LISTS (None = the
    preset's default); name: the source as error messages name it.
    Returns ``(model, config, class_list, report)``: our ODIN in eval mode with the converted
    weights loaded (weights the source lacks keep their seed-0 init, only with
    ``allow_missing``). Raises InputError when the source does not fit the preset.
    """
    import torch

    from odinseg.data import classes as class_lists
    from odinseg.errors import InputError
    from odinseg.model import convert, presets
    from odinseg.model.odin import ODIN

    if fmt not in ("odin", "mask2former"):
        raise InputError(f"format: expected 'odin' or 'mask2former', got {fmt!r}")
    if preset not in PRESETS:
        raise InputError(f"preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
    classes = classes or DEFAULT_CLASSES.get(preset, "scannet20")
    if classes not in CLASS_LISTS:
        raise InputError(f"classes: expected one of {', '.join(CLASS_LISTS)}, got {classes!r}")
    layout = convert.checkpoint_layout(source)
    if layout is None:
        sample = ", ".join(list(source)[:3])
        raise InputError(f"{name}: keys match neither an ODIN nor a Mask2Former checkpoint (e.g. {sample}); "
                         f"is --format {fmt} right? (--format backbone reads backbone weights)")
    if layout == "odinseg":
        raise InputError(f"{name}: already odinseg weights (mask_decoder.*, pixel_decoder.*): load their "
                         "checkpoint folder (odinseg.load_model, segment --checkpoint), no conversion needed")
    if layout != fmt:
        found = {"odin": "an official ODIN", "mask2former": "a Mask2Former"}[layout]
        raise InputError(f"{name}: {found} checkpoint, not --format {fmt}: pass --format {layout}")
    class_list = getattr(class_lists, classes)()
    config = getattr(presets, preset)(num_classes=len(class_list.ids))
    if fmt == "odin":
        config.token_mode = "official"
    torch.manual_seed(0)
    model = ODIN(config)
    if fmt == "odin":
        rows = convert.odin_class_rows(class_list.ids, classes)
        state, report = convert.convert_odin(source, model, class_rows=rows)
    else:
        state, report = convert.convert_mask2former(source, model)
    _check_report(report, name=name, preset=preset, fmt=fmt, allowed=("",) if allow_missing else (),
                  allow_missing=allow_missing)
    own = model.state_dict()
    model.load_state_dict({**{k: own[k] for k in own if k not in state}, **state})
    return model.eval(), config, class_list, report


def _print_report(report) -> None:
    for category in ("loaded", "missing", "unexpected", "mismatched", "dropped"):
        print(f"{category}: {len(getattr(report, category))}")


def run(args: argparse.Namespace) -> int:
    import torch

    from odinseg.model import convert, presets
    from odinseg.model.backbone import BackboneConfig, build_backbone

    source = convert.load_weights_file(args.source)
    if args.format == "backbone":
        from safetensors.torch import save_file

        config = getattr(presets, args.preset)()
        name = args.backbone or config.backbone.name
        torch.manual_seed(0)
        model = build_backbone(BackboneConfig(name=name, norm=config.backbone.norm))
        state, report = convert.convert_backbone(source, model)
        allowed: tuple[str, ...] = getattr(model, "segmentation_only_prefixes", ())
        _check_report(report, name=args.source, preset=args.preset, fmt=args.format,
                      allowed=("",) if args.allow_missing else allowed, allow_missing=args.allow_missing)
        own = model.state_dict()
        model.load_state_dict({**{k: own[k] for k in own if k not in state}, **state})
        _print_report(report)
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, args.output)
    else:
        from odinseg.checkpoint import save_model

        model, config, class_list, report = convert_checkpoint(
            source, fmt=args.format, preset=args.preset, classes=args.classes,
            allow_missing=args.allow_missing, name=args.source)
        _print_report(report)
        save_model(model, config, class_list, args.output)
    print(f"wrote {args.output}")
    return 0
