"""OpenVLA-OFT on top of the Prismatic backbone: L1 regression action head, proprio projector, parallel decoding
with bidirectional attention, the stage-B prompt and the stage-C fixed-slot neural prompt.

Sequence (one sample, spec "Sequence"):

    [BOS] + n_images·256 patch tokens + [proprio token] + prompt[1:] + chunk·A placeholders (zeroed) + [EOS]

``prompt`` includes BOS and ends with the space piece; P = len(prompt) - 1. The action head reads the last hidden
states (after the final RMSNorm) *shifted by one*: positions ``[n_vis + P, n_vis + P + chunk·A)`` where ``n_vis``
= patches (+1 with proprio) — i.e. the state one position before each placeholder, as OFT's label-shifted masks
select at training time. Batches are right padded (pad id 32000); the attention mask covers padding only.

Stage C: prompt = prefix (10 ids) + 38 slots + suffix (5 ids) = 53; the slot embeddings are replaced by the
encoder output Z [B, 38, D]; P = 52 for every sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vla_bridge.config import VLAConfig
from vla_bridge.prismatic import PrismaticVLA
from vla_bridge.tokenizer import PromptTokenizer, fixed_slot_layout, stage_b_prompt_ids


# ---------------------------------------------------------------------------------------------------------------
# heads (module / key names as OpenVLA-OFT's action_heads.py and projectors.py)

class MLPResNetBlock(nn.Module):
    """x + ReLU(Linear(LayerNorm(x))) (pre-LN residual MLP; keys ``ffn.0`` LayerNorm, ``ffn.1`` Linear)."""

    def __init__(self, dim: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LayerNorm(in) → Linear(in→h) → ReLU → blocks → LayerNorm(h) → Linear(h→out)."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for blk in self.mlp_resnet_blocks:
            x = blk(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """hidden [B, chunk·A, D] → reshape [B, chunk, A·D] → MLPResNet(2 blocks, width ``hidden_dim``) → [B, chunk, A].

    151,117,831 parameters at D = 4096, A = 7.

    ``action_queries=True`` (ours, tiny presets only): the head also owns ``queries`` [chunk·A, D], learned
    input embeddings of the chunk·A placeholder tokens (OFT zeroes them). In a 2-layer random decoder a zero
    placeholder has no identity of its own: RMSNorm(0) = 0 gives q = k = v = 0, so every placeholder receives the
    same attention average and all chunk steps after the first collapse to one output (measured in
    docs/method.md). A 32-layer pretrained Llama separates them through RoPE over depth; the tiny model cannot.
    """

    def __init__(self, input_dim: int, hidden_dim: int, action_dim: int, chunk: int, action_queries: bool = False):
        super().__init__()
        self.action_dim, self.chunk = action_dim, chunk
        self.model = MLPResNet(num_blocks=2, input_dim=input_dim * action_dim, hidden_dim=hidden_dim,
                               output_dim=action_dim)
        if action_queries:
            self.queries = nn.Parameter(torch.randn(chunk * action_dim, input_dim) * 0.02)
        else:
            self.queries = None

    def predict_action(self, actions_hidden: torch.Tensor) -> torch.Tensor:
        b = actions_hidden.shape[0]
        return self.model(actions_hidden.reshape(b, self.chunk, -1))

    forward = predict_action


class ProprioProjector(nn.Module):
    """Linear(P→D) → GELU → Linear(D→D): one token of normalised proprio."""

    def __init__(self, proprio_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))


# ---------------------------------------------------------------------------------------------------------------
# prompts → id batches

@dataclass
class PromptBatch:
    """Right-padded token ids of a batch (prompt + placeholders + EOS).

    input_ids long [B, L]; attention_mask bool [B, L] (True = valid); prompt_len long [B] = P (prompt tokens
    excluding BOS); slot_start: index into input_ids of the first neural slot (fixed-slot layout) or None.
    """

    input_ids: torch.Tensor
    attention_mask: torch.Tensor
    prompt_len: torch.Tensor
    slot_start: int | None = None
    all_valid: bool = False  # nothing padded (known on the host): no mask, no device sync, SDPA flash kernel

    def to(self, device) -> "PromptBatch":
        return PromptBatch(self.input_ids.to(device), self.attention_mask.to(device), self.prompt_len.to(device),
                           self.slot_start, self.all_valid)


def drop_instructions(instructions: Sequence[str], p: float, seed: int, step: int) -> list[str]:
    """(ours) Stage B's instruction dropout: each instruction replaced by the empty one ("": the prompt without
    instruction words) with probability ``p``, drawn from (seed, step) so that a resumed run drops the same ones."""
    if p <= 0:
        return instructions
    drop = np.random.default_rng([seed, 0x1D, step]).random(len(instructions)) < p
    return ["" if d else x for d, x in zip(drop, instructions)]


def build_prompt_batch(prompts: Sequence[Sequence[int]], cfg: VLAConfig, *, slot_start: int | None = None,
                       placeholder_id: int | None = None) -> PromptBatch:
    """Append ``chunk·A`` placeholder ids and EOS to every prompt and right-pad with ``cfg.pad_token_id``.

    Placeholder ids are irrelevant (their embeddings are zeroed); we use the pad id (ours).
    """
    if not prompts:
        raise ValueError("build_prompt_batch: got no prompts.")
    ph = cfg.pad_token_id if placeholder_id is None else placeholder_id
    n_act = cfg.n_action_tokens
    seqs = [list(p) + [ph] * n_act + [cfg.eos_token_id] for p in prompts]
    length = max(len(s) for s in seqs)
    ids = torch.full((len(seqs), length), cfg.pad_token_id, dtype=torch.long)
    mask = torch.zeros((len(seqs), length), dtype=torch.bool)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = torch.tensor(s, dtype=torch.long)
        mask[i, : len(s)] = True
    plen = torch.tensor([len(p) - 1 for p in prompts], dtype=torch.long)
    return PromptBatch(ids, mask, plen, slot_start, all_valid=len({len(s) for s in seqs}) == 1)


def stage_b_batch(tok: PromptTokenizer, instructions: Sequence[str], cfg: VLAConfig) -> PromptBatch:
    """Language-conditioned batch: one stage-B prompt per instruction."""
    return build_prompt_batch([stage_b_prompt_ids(tok, s) for s in instructions], cfg)


def fixed_slot_batch(tok: PromptTokenizer, batch: int, cfg: VLAConfig) -> PromptBatch:
    """Stage-C batch: ``prefix + n_neural_slots slot ids + suffix`` for every sample (53 prompt tokens)."""
    prefix, suffix = fixed_slot_layout(tok)
    prompt = prefix + [cfg.pad_token_id] * cfg.n_neural_slots + suffix
    return build_prompt_batch([prompt] * batch, cfg, slot_start=len(prefix))


# ---------------------------------------------------------------------------------------------------------------
# the policy network

class OFTPolicyModel(nn.Module):
    """OpenVLA-OFT policy: ``vla`` (PrismaticVLA, possibly wrapped by peft), ``action_head``, ``proprio_projector``.

    forward(pixels [B·n_images, 6, S, S], prompt: PromptBatch, proprio_norm [B, P] | None,
            slot_embeddings [B, n_slots, D] | None) -> normalised action chunk [B, chunk, A]
    """

    def __init__(self, cfg: VLAConfig, vla: PrismaticVLA | None = None):
        super().__init__()
        self.cfg = cfg
        self.vla = vla if vla is not None else PrismaticVLA(cfg)
        self.action_head = L1RegressionActionHead(cfg.hidden_size, cfg.head_width, cfg.action_dim, cfg.chunk,
                                                  action_queries=cfg.action_queries)
        self.proprio_projector = ProprioProjector(cfg.proprio_dim, cfg.hidden_size) if cfg.use_proprio else None

    @property
    def backbone(self) -> PrismaticVLA:
        """The PrismaticVLA under any peft wrapper."""
        v = self.vla
        return v.get_base_model() if hasattr(v, "get_base_model") else v

    @property
    def has_lora(self) -> bool:
        return hasattr(self.vla, "peft_config")

    def embed_prompt(self, prompt: PromptBatch, slot_embeddings: torch.Tensor | None) -> torch.Tensor:
        """Token embeddings [B, L, D] with placeholders zeroed (or set to the learned action queries, tiny
        presets; ours) and the neural slots replaced."""
        cfg = self.cfg
        emb = self.backbone.embed_tokens(prompt.input_ids)
        pos = torch.arange(emb.shape[1], device=emb.device)[None]
        start = 1 + prompt.prompt_len[:, None]
        act = (pos >= start) & (pos < start + cfg.n_action_tokens)
        emb = emb * (~act)[..., None].to(emb.dtype)
        q = self.action_head.queries
        if q is not None:
            rel = (pos - start).clamp(0, cfg.n_action_tokens - 1)
            # an embedding lookup, not ``q[rel]``: the backward of advanced indexing is an accumulating
            # index_put_, which on CPU adds with atomics in whatever order the threads meet (the queries' gradient
            # then differs in the last bit from run to run, and stage B drifts apart over training); embedding's
            # backward sums in a fixed order
            emb = emb + F.embedding(rel.expand(emb.shape[0], -1), q.to(emb.dtype)) * act[..., None].to(emb.dtype)
        if slot_embeddings is not None:
            if prompt.slot_start is None:
                raise ValueError("slot_embeddings given but the prompt batch has no neural slots; build it with "
                                 "fixed_slot_batch().")
            n = slot_embeddings.shape[1]
            if slot_embeddings.shape != (emb.shape[0], n, emb.shape[2]) or n != cfg.n_neural_slots:
                raise ValueError(f"neural latents: expected [B={emb.shape[0]}, {cfg.n_neural_slots}, "
                                 f"{emb.shape[2]}], got {tuple(slot_embeddings.shape)}.")
            s = prompt.slot_start
            emb = torch.cat([emb[:, :s], slot_embeddings.to(emb.dtype), emb[:, s + n:]], dim=1)
        return emb

    def forward(self, pixels: torch.Tensor | None, prompt: PromptBatch, proprio_norm: torch.Tensor | None = None,
                slot_embeddings: torch.Tensor | None = None, return_vision: bool = False,
                patches: torch.Tensor | None = None):
        """Normalised action chunk [B, chunk, A]; ``return_vision=True``: (chunk, the projected patch tokens
        [B, n_patches·n_images, D] the decoder saw), for stage B's vision probe (ours, tiny presets).

        patches: the projected patch tokens of these observations computed earlier (:meth:`vision_tokens`;
        then ``pixels`` is not read) — for a frozen policy whose images repeat (stage C's frame pool)."""
        cfg = self.cfg
        bb = self.backbone
        emb = self.embed_prompt(prompt, slot_embeddings)
        b = emb.shape[0]
        if patches is None:
            patches = self.vision_tokens(pixels.to(emb.dtype))
        elif patches.shape[1:] != (cfg.n_patches * cfg.n_images, emb.shape[2]):
            raise ValueError(f"patches: expected [B, {cfg.n_patches * cfg.n_images}, {emb.shape[2]}] projected patch "
                             f"tokens, got {tuple(patches.shape)}.")
        vis = patches = patches.to(emb.dtype)  # backbone dtype = embedding dtype
        if vis.shape[0] != b:
            raise ValueError(f"images: got {vis.shape[0]} observations for {b} prompts.")
        if cfg.use_proprio:
            if proprio_norm is None or proprio_norm.shape != (b, cfg.proprio_dim):
                got = None if proprio_norm is None else tuple(proprio_norm.shape)
                raise ValueError(f"proprio: expected [B={b}, {cfg.proprio_dim}] (normalised), got {got}.")
            pp = self.proprio_projector(proprio_norm.to(self.proprio_projector.fc1.weight.dtype))
            vis = torch.cat([vis, pp.to(emb.dtype)[:, None]], dim=1)
        n_vis = vis.shape[1]
        seq = torch.cat([emb[:, :1], vis, emb[:, 1:]], dim=1)
        mask = None
        if not prompt.all_valid:
            mask = torch.cat([prompt.attention_mask[:, :1],
                              torch.ones(b, n_vis, dtype=torch.bool, device=emb.device),
                              prompt.attention_mask[:, 1:]], dim=1)
        hidden = bb.decoder_hidden(seq, mask)
        idx = n_vis + prompt.prompt_len[:, None] + torch.arange(cfg.n_action_tokens, device=hidden.device)[None]
        act_hidden = torch.gather(hidden, 1, idx[..., None].expand(-1, -1, hidden.shape[2]))
        actions = self.action_head(act_hidden.to(self.action_head.model.fc1.weight.dtype))
        return (actions, patches) if return_vision else actions

    def vision_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """Projected patch tokens [B, n_patches·n_images, D] of preprocessed pixels [B·n_images, 6, S, S] (what
        :meth:`forward` puts between BOS and the prompt)."""
        return self.backbone.patch_embeddings(pixels)

    # language targets for the alignment loss --------------------------------------------------------------------
    def language_embedding(self, tok: PromptTokenizer, instruction: str) -> torch.Tensor:
        """float32 [D] (4096 for the paper): see :meth:`language_embeddings`."""
        return self.language_embeddings(tok, [instruction])[0]

    @torch.no_grad()
    def language_embeddings(self, tok: PromptTokenizer, instructions: Sequence[str]) -> torch.Tensor:
        """Masked mean of the frozen ``embed_tokens`` over each instruction's tokens -> float32 [N, D].

        The instruction is lowercased (as in the stage-B prompt) and tokenised alone, without BOS (ours: "valid
        instruction tokens" of the paper read as the instruction's own tokens).
        """
        ids = [tok.encode(s.lower(), add_bos=False) for s in instructions]
        if any(len(i) == 0 for i in ids):
            raise ValueError("language_embeddings: an instruction tokenised to nothing; pass non-empty strings.")
        length = max(len(i) for i in ids)
        table = self.backbone.embed_tokens.weight
        x = torch.full((len(ids), length), self.cfg.pad_token_id, dtype=torch.long, device=table.device)
        m = torch.zeros((len(ids), length), dtype=torch.float32, device=table.device)
        for r, i in enumerate(ids):
            x[r, : len(i)] = torch.tensor(i, device=table.device)
            m[r, : len(i)] = 1
        e = F.embedding(x, table).float()
        return (e * m[..., None]).sum(1) / m.sum(1, keepdim=True)

    @torch.no_grad()
    def contextual_language_embeddings(self, tok: PromptTokenizer, instructions: Sequence[str]) -> torch.Tensor:
        """(ours, tiny presets) Masked mean of the frozen LLM's last hidden states over each instruction's tokens
        -> float32 [N, D].

        Each lowercased instruction is run alone through the decoder as ``BOS + instruction tokens`` (no image, no
        proprio); the mean is over the instruction's positions. Unlike the token-embedding mean of
        :meth:`language_embeddings` it depends on word order: D2's two "opposite" pairs ("flex the index ... and
        extend the MRS ..." vs "extend the index ... and flex the MRS ...") are the same bag of tokens, so their
        token-embedding means are identical and no encoder can retrieve one from the other.
        """
        ids = [tok.encode(s.lower(), add_bos=False) for s in instructions]
        if any(len(i) == 0 for i in ids):
            raise ValueError("contextual_language_embeddings: an instruction tokenised to nothing; pass non-empty "
                             "strings.")
        table = self.backbone.embed_tokens.weight
        out = []
        for i in ids:  # one at a time: no padding, so nothing to mask inside the decoder
            x = torch.tensor([[tok.bos_id] + list(i)], dtype=torch.long, device=table.device)
            h = self.backbone.decoder_hidden(F.embedding(x, table), None)
            out.append(h[0, 1:].float().mean(0))
        return torch.stack(out)


def build_policy(cfg: VLAConfig, *, device="cpu", dtype: torch.dtype | None = None, seed: int | None = 0
                 ) -> OFTPolicyModel:
    """A randomly initialised policy of ``cfg`` on ``device`` (``"meta"``: shapes only, no memory).

    ``dtype`` casts all weights (e.g. ``torch.bfloat16``). For big models on GPU use ``device="meta"`` then
    :func:`materialize_`.
    """
    if seed is not None and str(device) != "meta":
        torch.manual_seed(seed)
    with torch.device(device):
        model = OFTPolicyModel(cfg)
    if str(device) != "meta":
        model.backbone.rebuild_rotary_(torch.device(device))
    if dtype is not None:
        model = model.to(dtype)
    return model


@torch.no_grad()
def materialize_(model: nn.Module, device, *, dtype: torch.dtype | None = None, seed: int = 0) -> nn.Module:
    """Allocate a meta-device model on ``device`` and fill it with a random init (for speed measurements and
    smoke runs; values are the modules' own ``reset_parameters`` where they have one, else norm weights 1,
    biases 0, other tensors N(0, 0.02))."""
    model.to_empty(device=device)
    if dtype is not None:
        model.to(dtype)
    g = torch.Generator(device=device).manual_seed(seed)
    done = set()
    for m in model.modules():
        if hasattr(m, "reset_parameters") and callable(m.reset_parameters):
            try:
                m.reset_parameters()
                done.update(id(p) for p in m.parameters(recurse=False))
            except Exception:  # noqa: BLE001 - fall back to the generic init below
                pass
    for name, p in model.named_parameters():
        if id(p) in done:
            continue
        if p.ndim == 1 and ("norm" in name or name.endswith("weight")):
            p.fill_(1.0)
        elif p.ndim == 1:
            p.zero_()
        else:
            p.copy_(torch.randn(p.shape, generator=g, device=device, dtype=torch.float32).mul_(0.02).to(p.dtype))
    for m in model.modules():
        if isinstance(m, PrismaticVLA):
            m.rebuild_rotary_(torch.device(device))
    return model


# ---------------------------------------------------------------------------------------------------------------
# LoRA

def lora_target_modules(vla: nn.Module) -> list[str]:
    """Full names of the modules LoRA wraps: every ``nn.Linear`` of both ViTs (incl. SigLIP's attn_pool), the
    projector and the LLM (incl. ``lm_head``), plus both ViTs' patch-embedding ``Conv2d`` (spec: this is what
    reproduces the paper's 278.76M / 194.79M trainable parameters; current peft's ``"all-linear"`` would skip
    lm_head and the convs, so the list is explicit)."""
    names = [n for n, m in vla.named_modules() if isinstance(m, nn.Linear)]
    names += [n for n, m in vla.named_modules() if isinstance(m, nn.Conv2d) and n.endswith("patch_embed.proj")]
    return sorted(names)


def apply_lora(model: OFTPolicyModel, *, rank: int | None = None, alpha: int | None = None,
               dropout: float | None = None, targets: Sequence[str] | None = None) -> OFTPolicyModel:
    """Wrap ``model.vla`` with peft LoRA (defaults from ``model.cfg``: r 32, alpha 16, dropout 0) in place.

    Afterwards only LoRA weights of the backbone require grad; the action head and proprio projector keep
    theirs (trainable = LoRA + heads, as in the paper). Returns ``model``.
    """
    from peft import LoraConfig, get_peft_model

    if model.has_lora:
        raise ValueError("model already has LoRA adapters; build a fresh policy or load it without 'lora'.")
    cfg = model.cfg
    tm = list(targets) if targets is not None else lora_target_modules(model.vla)
    lc = LoraConfig(r=rank or cfg.lora_rank, lora_alpha=alpha or cfg.lora_alpha,
                    lora_dropout=cfg.lora_dropout if dropout is None else dropout, target_modules=tm,
                    bias="none", init_lora_weights=True)
    model.vla = get_peft_model(model.vla, lc)
    return model


def trainable_parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
