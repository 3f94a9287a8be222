"""Checkpoint folders: resolve, read, build the model, write, export and convert.

A checkpoint folder (docs/design.md#checkpoints) holds ``model.safetensors`` + ``config.yaml`` (the
model's ODINConfig) + ``classes.json``, and optionally ``inference.yaml`` (Segmenter defaults
that suit the model, read by ``odinseg.inference.load_model``). A preset name stands for a
randomly initialised model of that preset.

This module sits above ``odinseg.model`` and below ``odinseg.train`` / ``odinseg.inference``,
so training tools, weight conversion and the API share one reader and one writer.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from odinseg.data.classes import ClassList, scannet20
from odinseg.errors import InputError

# torch loads on first use: the CLI's parsers read this module's constants
if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

SHIPPED_MODEL = Path(__file__).resolve().parent / "resources" / "odin_tiny_synthetic"
CHECKPOINT_FILES = ("model.safetensors", "config.yaml", "classes.json")
# Optional file of a checkpoint folder: SegmenterConfig defaults that suit that model.
INFERENCE_FILE = "inference.yaml"
# convert_checkpoint: the source formats, the class lists a converted model may predict, and
# the class list a preset gets when none is named
CONVERT_FORMATS = ("odin", "mask2former", "backbone")
CONVERT_CLASS_LISTS = ("scannet20", "scannet200", "coco", "matterport3d", "s3dis", "ai2thor")
DEFAULT_CLASSES = {"mask2former_r50": "coco", "mask2former_swin_b": "coco"}


def save_model(model: torch.nn.Module, config, classes: ClassList, folder: str | Path, *,
               half: bool = False) -> Path:
    """Write a checkpoint folder: model.safetensors (fp16 with ``half``), config.yaml (the
    model's ODINConfig), classes.json."""
    from safetensors.torch import save_file

    from odinseg.config import save_config

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}
    save_file(state, str(folder / "model.safetensors"))
    save_config(config, folder / "config.yaml")
    (folder / "classes.json").write_text(json.dumps(classes.to_json(), indent=1) + "\n", encoding="utf-8")
    return folder


def _read_classes(path: Path) -> ClassList:
    try:
        return ClassList.from_json(json.loads(path.read_text(encoding="utf-8")))
    except FileNotFoundError:
        raise InputError(f"{path}: not found (a checkpoint folder needs {', '.join(CHECKPOINT_FILES)})") from None
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"{path}: not a valid class list ({error})") from None


def _read_weights(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise InputError(f"{path}: not found (a checkpoint folder needs {', '.join(CHECKPOINT_FILES)})")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as error:
        raise InputError(f"{path}: unreadable safetensors file ({error})") from None
    # the shipped model stores fp16/bf16: upcast to float32 for inference
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def resolve_checkpoint(folder_or_preset: str | Path | None) -> Path | str:
    """The checkpoint folder (or preset name) that ``folder_or_preset`` names; InputError
    when it is neither a folder with the checkpoint files nor a preset."""
    from odinseg.model.presets import preset_names

    if folder_or_preset is None:
        if not (SHIPPED_MODEL / CHECKPOINT_FILES[0]).is_file():
            raise InputError(f"{SHIPPED_MODEL}: the shipped model is not installed; pass a checkpoint folder")
        return SHIPPED_MODEL
    if isinstance(folder_or_preset, str) and folder_or_preset in preset_names():
        return folder_or_preset
    folder = Path(folder_or_preset)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a checkpoint folder ({', '.join(CHECKPOINT_FILES)}) "
                         f"nor a preset name ({', '.join(preset_names())})")
    for name in CHECKPOINT_FILES:
        if not (folder / name).is_file():
            raise InputError(f"{folder / name}: not found (a checkpoint folder needs "
                             f"{', '.join(CHECKPOINT_FILES)})")
    return folder


def class_head_kind(checkpoint: str | Path) -> str:
    """"linear" (closed vocabulary) or "text" (open vocabulary) for a resolved checkpoint
    folder or preset name, read from its config without loading any weight."""
    from odinseg.config import load_config
    from odinseg.model.odin import ODINConfig
    from odinseg.model.presets import build_preset

    if isinstance(checkpoint, str):
        return build_preset(checkpoint, num_classes=len(scannet20())).class_head.kind
    return load_config(Path(checkpoint) / "config.yaml", ODINConfig).class_head.kind


def build_model(folder_or_preset: str | Path | None = None):
    """(model, classes, folder) from a checkpoint folder, a preset name (random weights;
    folder None) or, with None, the shipped model."""
    from odinseg.config import load_config
    from odinseg.model.odin import ODIN, ODINConfig
    from odinseg.model.presets import build_preset

    resolved = resolve_checkpoint(folder_or_preset)
    if isinstance(resolved, str):
        log.warning("preset %s: randomly initialised weights (untrained)", resolved)
        classes = scannet20()
        return ODIN(build_preset(resolved, num_classes=len(classes))), classes, None
    folder = resolved
    config = load_config(folder / "config.yaml", ODINConfig)
    # The checkpoint holds every weight: skip the backbone's pre-trained initialisation (its
    # file, e.g. the optional ImageNet MobileNetV2 package, need not exist where we infer).
    config.backbone.weights = ""
    classes = _read_classes(folder / "classes.json")
    state = _read_weights(folder / "model.safetensors")
    model = ODIN(config)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise InputError(f"{folder / 'model.safetensors'}: weights do not match config.yaml "
                         f"(missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})")
    return model, classes, folder


def export_checkpoint(source: str | Path, destination: str | Path, *, half: bool = True,
                      inference=None) -> Path:
    """Copy a checkpoint folder (e.g. a training run's ``RUN/checkpoints/step_<N>``) into a
    shippable one: weights in fp16 (``half``), config.yaml, classes.json and, when
    ``inference`` (a SegmenterConfig) is given, ``inference.yaml``. Returns the destination."""
    from odinseg.config import save_config

    model, classes, folder = build_model(source)
    if folder is None:
        raise InputError(f"{source}: a preset has no trained weights to export")
    destination = save_model(model, model.config, classes, destination, half=half)
    if inference is not None:
        save_config(inference, destination / INFERENCE_FILE)
    return destination


# ---------------------------------------------------------------------- official weights


def check_conversion(report, *, name: str, preset: str, fmt: str, allowed: tuple[str, ...],
                     allow_missing: bool) -> None:
    """InputError (one line, naming ``name``) unless the conversion ``report``
    (``odinseg.model.convert``) fills the model; missing keys under ``allowed`` prefixes pass."""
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
                       allow_missing: bool = False, name: str = "weights", text_encoder: str | None = None):
    """What ``convert-weights --format odin|mask2former`` does before writing the folder.

    source: the official state dict (``odinseg.model.convert.load_weights_file``); fmt:
    "odin" or "mask2former"; preset: a registered preset name; classes: one of
    CONVERT_CLASS_LISTS (None = the preset's default); name: the source as error messages
    name it; text_encoder: for an open-vocabulary ODIN checkpoint (the joint ScanNet + COCO
    model), the local roberta-base folder (never downloaded; its weights must equal the
    checkpoint's frozen copy). Returns ``(model, config, class_list, report)``: our ODIN in
    eval mode with the converted weights loaded (weights the source lacks keep their seed-0
    init, only with ``allow_missing``). A model converted from official ODIN weights gets
    ``token_mode: official``; an open-vocabulary one the text head with ``prompt_mode:
    official``, ODIN's prompt of ``classes`` (scannet20 or coco) as its default label set and
    the class list in that prompt's order. Raises InputError when the source does not fit.
    """
    import torch

    from odinseg.data.classes import CLASS_LISTS
    from odinseg.model import convert
    from odinseg.model.odin import ODIN
    from odinseg.model.presets import build_preset, preset_names

    if fmt not in ("odin", "mask2former"):
        raise InputError(f"format: expected 'odin' or 'mask2former', got {fmt!r}")
    if preset not in preset_names():
        raise InputError(f"preset: expected one of {', '.join(preset_names())}, got {preset!r}")
    classes = classes or DEFAULT_CLASSES.get(preset, "scannet20")
    if classes not in CONVERT_CLASS_LISTS:
        raise InputError(f"classes: expected one of {', '.join(CONVERT_CLASS_LISTS)}, got {classes!r}")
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
    class_list = CLASS_LISTS[classes]()
    config = build_preset(preset, num_classes=len(class_list.ids))
    open_vocab = fmt == "odin" and convert.is_open_vocab_checkpoint(source)
    if open_vocab and text_encoder is None:
        raise InputError(f"{name}: an open-vocabulary ODIN checkpoint (lang_encoder.* keys): pass --text-encoder "
                         "FOLDER, a local roberta-base folder")
    if text_encoder is not None and not open_vocab:
        raise InputError(f"--text-encoder: {name} has no open-vocabulary text head; leave the option out")
    if fmt == "odin":
        config.token_mode = "official"
    if open_vocab:
        from odinseg.model.open_vocab import open_vocab_config

        class_list, prompt = convert.odin_prompt(class_list)
        encoder_path = str(Path(text_encoder).expanduser().resolve())  # config.yaml works from any folder
        config = open_vocab_config(config, encoder_path=encoder_path, class_names=prompt,
                                   max_tokens=convert.open_vocab_max_tokens(source), prompt_mode="official")
    torch.manual_seed(0)
    model = ODIN(config)
    if open_vocab:
        state, report = convert.convert_odin(source, model)
        convert.check_text_encoder(source, model.mask_decoder.class_head.text_encoder.encoder, name=name,
                                   folder=str(text_encoder))
    elif fmt == "odin":
        rows = convert.odin_class_rows(class_list.ids, classes)
        state, report = convert.convert_odin(source, model, class_rows=rows)
    else:
        state, report = convert.convert_mask2former(source, model)
    check_conversion(report, name=name, preset=preset, fmt=fmt, allowed=("",) if allow_missing else (),
                     allow_missing=allow_missing)
    own = model.state_dict()
    model.load_state_dict({**{k: own[k] for k in own if k not in state}, **state})
    return model.eval(), config, class_list, report
