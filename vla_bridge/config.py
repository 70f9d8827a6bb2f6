"""``VLAConfig``: the shapes of the OpenVLA-OFT policy, its named presets, and the mapping to ``config.json``.

``paper`` is OpenVLA-7B (fused DINOv2 ViT-L/14-reg4 + SigLIP SO400M/14 at 224 px, Llama-2-7B, OFT L1 head and
proprio projector); ``tiny`` runs the same code with small widths (CPU tests, CI, quickstart).

>>> get_config("paper").hidden_size, get_config("paper-d2").action_dim
(4096, 2)
>>> get_config("tiny").n_patches
256
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from brainvla_jax.config import resolve_preset

DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"

#: Prompt pieces (spec "Stage B prompt" and "Stage C fixed-slot neural prompt").
STAGE_B_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
FIXED_PREFIX_TEXT = "In: What action should the robot take to"
FIXED_SUFFIX_TEXT = "?\nOut:"

AttnImpl = Literal["sdpa", "eager"]
_ATTN = ("sdpa", "eager")


@dataclass(frozen=True)
class VLAConfig:
    """Shapes of one OpenVLA-OFT policy (all widths; nothing here is a weight).

    Vision: two timm ViTs (``timm_model_ids``) with optional constructor overrides ``timm_kwargs`` (tiny widths),
    fed ``image_size``² images, ``n_images`` images per observation. LLM: a Llama decoder. OFT: action chunk
    ``chunk`` × ``action_dim``, proprio ``proprio_dim`` (one projected token), head width ``head_hidden``
    (defaults to ``hidden_size``). Stage C: ``n_neural_slots`` soft-prompt slots. LoRA: rank/alpha/dropout.
    """

    name: str = "paper"
    # the shapes of released weights: building it needs a local checkpoint directory (``--base``); False for
    # the tiny presets, which are randomly initialised (an explicit field instead of testing the name). A property
    # of the preset, not a shape: left out of equality (a config read back from a checkpoint directory equals it)
    needs_base: bool = field(default=True, compare=False)
    timm_model_ids: tuple[str, str] = (DINO_ID, SIGLIP_ID)
    timm_kwargs: tuple[Mapping[str, Any], Mapping[str, Any]] = field(default_factory=lambda: ({}, {}))
    image_size: int = 224
    n_images: int = 1
    # Llama decoder (Llama-2-7B shapes; LlamaConfig defaults where the checkpoint's text_config is silent)
    hidden_size: int = 4096
    intermediate_size: int = 11008
    num_layers: int = 32
    num_heads: int = 32
    num_kv_heads: int | None = None
    vocab_size: int = 32064
    pad_token_id: int = 32000
    bos_token_id: int = 1
    eos_token_id: int = 2
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-6
    max_position_embeddings: int = 2048
    # OFT heads
    action_dim: int = 7
    proprio_dim: int = 7
    use_proprio: bool = True
    chunk: int = 8
    head_hidden: int | None = None
    # (ours, tiny presets) learned placeholder embeddings instead of zeros; see oft.L1RegressionActionHead
    action_queries: bool = False
    # stage C fixed-slot prompt
    n_neural_slots: int = 38
    # LoRA (paper: r 32, alpha 16, dropout 0)
    lora_rank: int = 32
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    attn_implementation: AttnImpl = "sdpa"

    def __post_init__(self):
        ints = dict(image_size=self.image_size, n_images=self.n_images, hidden_size=self.hidden_size,
                    intermediate_size=self.intermediate_size, num_layers=self.num_layers, num_heads=self.num_heads,
                    vocab_size=self.vocab_size, action_dim=self.action_dim, proprio_dim=self.proprio_dim,
                    chunk=self.chunk, n_neural_slots=self.n_neural_slots, lora_rank=self.lora_rank)
        for k, v in ints.items():
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"VLAConfig.{k} must be a positive int, got {v!r}; fix the preset or override.")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"VLAConfig.hidden_size ({self.hidden_size}) must be divisible by num_heads "
                             f"({self.num_heads}).")
        if self.attn_implementation not in _ATTN:
            raise ValueError(f"VLAConfig.attn_implementation must be one of {_ATTN}, got "
                             f"{self.attn_implementation!r}.")
        if len(self.timm_model_ids) != 2 or len(self.timm_kwargs) != 2:
            raise ValueError("VLAConfig expects the fused backbone: two timm_model_ids and two timm_kwargs "
                             f"(DINOv2 first), got {self.timm_model_ids!r} / {len(self.timm_kwargs)} kwargs.")
        if not (0 <= self.pad_token_id < self.vocab_size):
            raise ValueError(f"pad_token_id {self.pad_token_id} outside the vocabulary (size {self.vocab_size}).")

    # derived shapes ------------------------------------------------------------------------------------------
    @property
    def head_width(self) -> int:
        return self.head_hidden or self.hidden_size

    @property
    def patch_size(self) -> int:
        return 14

    @property
    def n_patches(self) -> int:
        """Patch tokens per image (224 px / 14 = 16 → 256)."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def n_vision_tokens(self) -> int:
        """``n_patch`` of the spec: patches of all images (+1 with proprio)."""
        return self.n_patches * self.n_images + (1 if self.use_proprio else 0)

    @property
    def n_action_tokens(self) -> int:
        return self.chunk * self.action_dim

    def replace(self, **kw) -> "VLAConfig":
        return dataclasses.replace(self, **kw)

    def llama_config(self):
        """The ``transformers.LlamaConfig`` of the decoder (bidirectional: ``is_causal=False``)."""
        from transformers import LlamaConfig

        cfg = LlamaConfig(
            vocab_size=self.vocab_size, hidden_size=self.hidden_size, intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_layers, num_attention_heads=self.num_heads,
            num_key_value_heads=self.num_kv_heads or self.num_heads, rms_norm_eps=self.rms_norm_eps,
            max_position_embeddings=self.max_position_embeddings, pad_token_id=self.pad_token_id,
            bos_token_id=self.bos_token_id, eos_token_id=self.eos_token_id,
            rope_parameters={"rope_type": "default", "rope_theta": float(self.rope_theta)},
            tie_word_embeddings=False,
        )
        cfg._attn_implementation = self.attn_implementation
        # OFT parallel decoding: bidirectional attention, padding-only mask (create_bidirectional_mask).
        cfg.is_causal = False
        return cfg


def _tiny_timm_kwargs():
    # spec "Tiny configuration": embed 32/48, depth 4 (features from block 2), 2 heads, 224 px (256 patches)
    return ({"embed_dim": 32, "depth": 4, "num_heads": 2}, {"embed_dim": 48, "depth": 4, "num_heads": 2})


_PAPER = VLAConfig()
# (ours) the tiny presets give the chunk·A placeholders learned embeddings (action_queries): with zeroed
# placeholders a random 2-layer decoder collapses every chunk step after the first to one output
# (docs/method.md, "Why stage B could not fit").
_TINY = VLAConfig(name="tiny", timm_kwargs=_tiny_timm_kwargs(), hidden_size=64, intermediate_size=128,
                  num_layers=2, num_heads=4, lora_rank=8, lora_alpha=4,  # (ours) same alpha/r = 0.5
                  action_queries=True, needs_base=False)

#: Named presets. ``-d1``/``-d2`` set action/proprio dims 7/7 and 2/2 (paper D1 / D2); ``debug`` = tiny.
PRESETS: dict[str, VLAConfig] = {
    "paper": _PAPER,
    "paper-d1": _PAPER.replace(name="paper-d1"),
    "paper-d2": _PAPER.replace(name="paper-d2", action_dim=2, proprio_dim=2),
    "tiny": _TINY,
    "tiny-d1": _TINY.replace(name="tiny-d1"),
    "tiny-d2": _TINY.replace(name="tiny-d2", action_dim=2, proprio_dim=2),
    "debug": _TINY.replace(name="debug"),
}


def get_config(name: str = "paper", **overrides) -> VLAConfig:
    """Look up a preset (``ValueError`` with "did you mean" on typos) and apply field overrides."""
    cfg = resolve_preset(name, PRESETS, kind="VLA preset")
    return cfg.replace(**overrides) if overrides else cfg


# ---------------------------------------------------------------------------------------------------------------
# config.json (OpenVLA HF layout) <-> VLAConfig

_TEXT_DEFAULT_KEYS = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads")


def to_hf_config(cfg: VLAConfig, norm_stats: Mapping | None = None) -> dict:
    """The ``config.json`` dict of an OpenVLA directory for ``cfg`` (fields as OpenVLA writes them).

    ``text_config`` stays minimal where the decoder is Llama-2-7B (as in the released checkpoint); other widths
    are written out. Non-default ViT widths go into ``timm_model_kwargs`` (ours; absent in OpenVLA files).
    OFT shapes (chunk, action/proprio dims) are not in OpenVLA's config: they live in ``brainvla_policy.json``.
    """
    text = {"model_type": "llama", "pad_token_id": cfg.pad_token_id, "torch_dtype": "bfloat16",
            "vocab_size": cfg.vocab_size}
    llama7b = _PAPER
    for ours, theirs in (("hidden_size", "hidden_size"), ("intermediate_size", "intermediate_size"),
                         ("num_layers", "num_hidden_layers"), ("num_heads", "num_attention_heads"),
                         ("rms_norm_eps", "rms_norm_eps"), ("max_position_embeddings", "max_position_embeddings")):
        if getattr(cfg, ours) != getattr(llama7b, ours):
            text[theirs] = getattr(cfg, ours)
    if cfg.num_kv_heads not in (None, cfg.num_heads):
        text["num_key_value_heads"] = cfg.num_kv_heads
    if cfg.rope_theta != llama7b.rope_theta:
        text["rope_theta"] = cfg.rope_theta
    out = {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [cfg.image_size, cfg.image_size],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": cfg.max_position_embeddings,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": dict(norm_stats or {}),
        "output_projector_states": False,
        "pad_to_multiple_of": 64,
        "pad_token_id": cfg.pad_token_id,
        "text_config": text,
        "timm_model_ids": list(cfg.timm_model_ids),
        "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "num_images_in_input": cfg.n_images,
    }
    if any(cfg.timm_kwargs):
        out["timm_model_kwargs"] = [dict(k) for k in cfg.timm_kwargs]
    if cfg.action_queries:
        out["action_queries"] = True  # ours: learned placeholder embeddings (tiny presets)
    return out


def from_hf_config(d: Mapping, **overrides) -> VLAConfig:
    """``VLAConfig`` from an OpenVLA ``config.json`` dict (+ overrides, e.g. OFT dims read from the head files).

    The text config is resolved through ``LlamaConfig`` so that silent fields take its defaults, exactly as the
    released checkpoint is meant to be read.
    """
    from transformers import LlamaConfig

    if d.get("model_type") != "openvla":
        raise ValueError(f"config.json: expected model_type 'openvla', found {d.get('model_type')!r}; point the "
                         "loader at an OpenVLA / OpenVLA-OFT checkpoint directory.")
    if not d.get("use_fused_vision_backbone", True) or len(d.get("timm_model_ids", [])) != 2:
        raise ValueError("config.json: only the fused DINOv2+SigLIP backbone is supported "
                         f"(use_fused_vision_backbone true, two timm_model_ids); found "
                         f"{d.get('use_fused_vision_backbone')!r}, {d.get('timm_model_ids')!r}.")
    acts = d.get("timm_override_act_layers") or [None, None]
    if any(a is not None for a in acts):
        raise ValueError(f"config.json: timm_override_act_layers {acts!r} not supported (expected [null, null]).")
    sizes = d.get("image_sizes", [224, 224])
    if len(set(sizes)) != 1:
        raise ValueError(f"config.json: both backbones must take the same image size, found {sizes!r}.")
    text = {k: v for k, v in dict(d.get("text_config") or {}).items() if k not in ("model_type", "torch_dtype")}
    lc = LlamaConfig(**text)
    rope = getattr(lc, "rope_parameters", None) or {}
    theta = float(rope.get("rope_theta", getattr(lc, "rope_theta", 10000.0)))
    if rope.get("rope_type", "default") != "default":
        raise ValueError(f"config.json: rope type {rope.get('rope_type')!r} not supported (expected default).")
    tk = d.get("timm_model_kwargs") or [{}, {}]
    kw = dict(
        name=str(d.get("name_or_path", "openvla")),
        timm_model_ids=tuple(d["timm_model_ids"]), timm_kwargs=(dict(tk[0]), dict(tk[1])),
        image_size=int(sizes[0]), n_images=int(d.get("num_images_in_input", 1) or 1),
        hidden_size=lc.hidden_size, intermediate_size=lc.intermediate_size, num_layers=lc.num_hidden_layers,
        num_heads=lc.num_attention_heads,
        num_kv_heads=None if lc.num_key_value_heads in (None, lc.num_attention_heads) else lc.num_key_value_heads,
        vocab_size=lc.vocab_size, pad_token_id=int(d.get("pad_token_id", lc.pad_token_id or 32000)),
        rope_theta=theta, rms_norm_eps=float(lc.rms_norm_eps), max_position_embeddings=lc.max_position_embeddings,
        action_queries=bool(d.get("action_queries", False)),
    )
    kw.update(overrides)
    return VLAConfig(**kw)
