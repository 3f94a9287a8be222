"""The open-vocabulary class head (docs/design.md#open-vocabulary-head) and the class-head choice of ODINConfig.

``ClassHeadConfig.kind``: "linear" (closed vocabulary, Linear(d, C+1)) or "text": the class
names are encoded as a prompt by a frozen text encoder (:mod:`odinseg.model.text`), the
queries cross-attend to those tokens in every decoder layer (the decoder's text slot,
``decoder.text_cross_attention``), and

    logit[q, c] = mean over the tokens t of class c of cos(Linear(query_q), token_t) / 0.07,

the last class ``__background__`` giving the no-object column, so post-processing and losses
are those of the closed head; a class with no token (only in official prompt mode, truncated
away) scores ``ABSENT_CLASS_LOGIT`` (ODIN's -100). The label set is an input: the same weights
score any list of names (``encode_classes(model, names)`` -> ``model(batch, text=...)``).
This is ODIN's ``open_vocab_class_pred`` (no bias, no learned scale); an official
open-vocabulary checkpoint converts into it (``odinseg.model.convert.rename_odin_predictor``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as F

from odinseg.errors import InputError
from odinseg.model.mask_decoder import ClassHead, TextTokens
from odinseg.model.text import TextEncoder, TextEncoderConfig, build_prompt

if TYPE_CHECKING:  # odin.py imports this module
    from odinseg.model.odin import ODINConfig

CLASS_HEADS = ("linear", "text")
# logit of a class without tokens (ODIN's convert_grounding_to_od_logits_batched fill value)
ABSENT_CLASS_LOGIT = -100.0


@dataclass
class ClassHeadConfig:
    """kind: "linear" | "text"; temperature: the cosine logits are divided by it (0.07);
    text_encoder: where the frozen encoder comes from; class_names: the default label set
    (num_classes names) scored when a forward gets no ``text`` (empty: ``text`` is required).
    The last three apply to kind "text" only."""

    kind: str = "linear"
    temperature: float = 0.07
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    class_names: tuple[str, ...] = ()


def text_class_logits(queries: torch.Tensor, tokens: torch.Tensor, token_class: torch.Tensor,
                      num_classes: int, temperature: float) -> torch.Tensor:
    """Mean per class of the token cosine similarities, over the temperature;
    ``ABSENT_CLASS_LOGIT`` for a class without tokens.

    queries: [B,Q,d] (already projected); tokens: [B or 1,S,d]; token_class: [B or 1,S] int64
    (-1 = no class); num_classes: C+1. Returns [B,Q,C+1].
    """
    cos = F.normalize(queries, dim=-1) @ F.normalize(tokens, dim=-1).transpose(1, 2)  # [B,Q,S]
    member = (token_class[..., None] == torch.arange(num_classes, device=token_class.device))  # [B,S,C+1]
    present = member.any(1)[:, None, :]  # [B or 1,1,C+1]
    member = member.to(cos.dtype)
    mean = member / member.sum(1, keepdim=True).clamp(min=1)  # averaging weights per class
    logits = cos @ mean / temperature
    return torch.where(present, logits, torch.full_like(logits, ABSENT_CLASS_LOGIT))


class TextClassHead(ClassHead):
    """Open vocabulary: ``forward(queries [B,Q,d], text: PromptTokens) -> [B,Q,C'+1]`` where
    C' is the number of names in the prompt. ``encode(names)`` builds that prompt."""

    def __init__(self, dim: int, num_classes: int, config: ClassHeadConfig) -> None:
        super().__init__()
        if config.temperature <= 0:
            raise InputError(f"class_head.temperature: expected > 0, got {config.temperature}")
        self.num_classes = num_classes  # of the training label set; any prompt may be scored
        self.temperature = config.temperature
        if config.class_names and len(config.class_names) != num_classes:
            raise InputError(f"class_head.class_names: expected num_classes={num_classes} names, "
                             f"got {len(config.class_names)}")
        if config.class_names:  # bad names fail here, not at the first forward
            build_prompt(config.class_names, mode=config.text_encoder.prompt_mode)
        self.class_names = tuple(config.class_names)
        self.text_encoder = TextEncoder(config.text_encoder, dim=dim)
        self.class_embed = nn.Linear(dim, dim)  # ODIN's name: Linear(d, d) on the normed queries

    def default_text(self) -> TextTokens | None:
        """The prompt of ``class_names`` (projected anew each call: the projection trains)."""
        return self.encode(self.class_names) if self.class_names else None

    def encode(self, class_names: Sequence[str]) -> TextTokens:
        """PromptTokens of ``class_names`` (B = 1; the decoder broadcasts it over the batch)."""
        return self.text_encoder(class_names)

    def forward(self, queries: torch.Tensor, text: TextTokens | None = None) -> torch.Tensor:
        token_class = getattr(text, "token_class", None)
        if token_class is None:
            raise InputError("text: the open-vocabulary class head needs the encoded class names "
                             "(text=odinseg.model.open_vocab.encode_classes(model, names), or set "
                             "class_head.class_names)")
        return text_class_logits(self.class_embed(queries), text.feats, token_class,
                                 text.num_classes, self.temperature)


def build_class_head(config: ClassHeadConfig, *, dim: int, num_classes: int,
                     text_cross_attention: bool) -> ClassHead | None:
    """The head ``config`` asks for; None for "linear" (the decoder's own Linear head)."""
    if config.kind not in CLASS_HEADS:
        raise InputError(f"class_head.kind: expected one of {CLASS_HEADS}, got {config.kind!r}")
    if config.kind == "linear":
        return None
    if not text_cross_attention:
        raise InputError("class_head.kind='text': needs decoder.text_cross_attention=true "
                         "(queries attend to the class names)")
    return TextClassHead(dim, num_classes, config)


def encode_classes(model: nn.Module, class_names: Sequence[str]) -> TextTokens:
    """The ``text=`` argument of ``ODIN.forward`` for ``class_names`` (a text-head model, or
    one wrapped in DistributedDataParallel)."""
    head = getattr(model, "module", model).mask_decoder.class_head
    if not isinstance(head, TextClassHead):
        raise InputError(f"model: has a {type(head).__name__}, not the open-vocabulary head "
                         "(class_head.kind='text')")
    return head.encode(class_names)


def open_vocab_config(config: ODINConfig, *, encoder_path: str = "", max_tokens: int = 256,
                      class_names: Sequence[str] = (), prompt_mode: str = "ours") -> ODINConfig:
    """A copy of an ODINConfig with the text class head and the decoder's text cross-attention
    (``class_names``: the default label set, ``config.num_classes`` names; ``prompt_mode``:
    "ours" or "official", odinseg.model.text)."""
    encoder = TextEncoderConfig(path=encoder_path, max_tokens=max_tokens, prompt_mode=prompt_mode)
    return replace(config, decoder=replace(config.decoder, text_cross_attention=True),
                   class_head=ClassHeadConfig(kind="text", class_names=tuple(class_names), text_encoder=encoder))


__all__ = [
    "ABSENT_CLASS_LOGIT",
    "CLASS_HEADS",
    "ClassHeadConfig",
    "TextClassHead",
    "build_class_head",
    "encode_classes",
    "open_vocab_config",
    "text_class_logits",
]
