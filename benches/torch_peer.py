"""PyTorch benchmark peer of avavla's policy step (`avavla bench`).

What it is: the AVA-VLA / OpenVLA-OFT network of a preset, rebuilt in eager PyTorch
(float32 on the CPU by default, `--device` and `--dtype` for others; random weights
from `torch.manual_seed`) with the shapes of the Rust model
in `crates/avavla-model/src/`, read from the same `configs/<preset>.toml`. It exists to
measure candle-vs-PyTorch speed at identical shapes; it is not a numerical replica (the
weights are random and differ from the Rust model's), but every matrix product has the
Rust shape and the op structure is the same: dual-branch ViT, projectors, the AVA module
scoring the visual tokens (omega), top-k token pruning by omega, the bidirectional
Llama/Qwen2 decoder with the additive bias log(omega) + mask, the MLPResNet action head
and the recurrent-state MLP B.

FLOPs are counted like `ops::matmul` (2*m*n*k for every matrix product, from the shapes
actually run), so `gflops_per_step` must equal the Rust bench's per row: that checks the
replica. Rows: AVA on at prune 0 / 0.5 / 0.7 / 0.9, then the OFT baseline (AVA and
state-init off); one observation per step, median over `--iters` after warm-up, under
`torch.inference_mode()`; the rows take turns, one step each per round, as in `avavla
bench`, and AVA over OFT is the median of the rounds' ratios. A training row follows: forward + backward + AdamW over a TBPTT
window (`crates/avavla-train/src/loss.rs`, `run_window`: r carried across steps, detached
every `--detach-after` steps, one backward per gradient segment).

Getting torch (CPU is enough):

    python3 -m venv .venv-torch && .venv-torch/bin/pip install torch

Run, next to the Rust numbers:

    .venv-torch/bin/python benches/torch_peer.py --preset quickstart --iters 10 --threads 1
    RAYON_NUM_THREADS=1 target/release/avavla bench --preset quickstart --iters 10

Options: `--json` prints one JSON object; `--train-iters 0` skips the training row;
`--sdpa` uses `F.scaled_dot_product_attention` instead of the explicit
softmax(q k^T / sqrt(d) + bias) v that `ops::attention` runs (same FLOPs counted).
`--device cuda[:N]` and `--dtype bf16` run the model on a GPU and in bfloat16
(benches/gpu.sh); the JSON report then has the GPU's peak allocated memory.
"""

import argparse
import json
import math
import re
import resource
import statistics
import sys
import time
import tomllib
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

CONFIGS = Path(__file__).resolve().parent.parent / "configs" / "models"
# The instruction of `bench::random_observation`, in OpenVLA's prompt (tokenizer.rs).
PROMPT = "In: What action should the robot take to put the red block in the blue bowl?\nOut:"
PRUNE_RATIOS = (0.0, 0.5, 0.7, 0.9)
MASKED = -1e9  # vla.rs: score bias of padded keys
FLOPS = [0]  # matrix-product FLOPs so far (ops::flops_so_far)
USE_SDPA = [False]


# ---------------------------------------------------------------- ops (ops/mod.rs) ----


class Linear(nn.Linear):
    """`ops::Linear`: x W^T + b, adding 2 * rows * in * out to the FLOP counter."""

    def forward(self, x):
        FLOPS[0] += 2 * x.numel() * self.out_features
        return super().forward(x)


def attention(q, k, v, bias=None):
    """`ops::attention`: softmax(q k^T / sqrt(d) + bias) v, no causal mask; q (B,H,Lq,d)."""
    b, h, lq, d = q.shape
    FLOPS[0] += 2 * 2 * b * h * lq * k.shape[2] * d  # q k^T and p v
    if USE_SDPA[0]:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    scores = q @ k.transpose(-1, -2) * d**-0.5
    if bias is not None:
        scores = scores + bias
    return scores.softmax(-1) @ v


def split_heads(x, heads):
    b, l, hd = x.shape
    return x.reshape(b, l, heads, hd // heads).transpose(1, 2)


def merge_heads(x):
    b, h, l, d = x.shape
    return x.transpose(1, 2).reshape(b, l, h * d)


def real(t):
    """`t` in the floating-point dtype the model runs in (`--dtype`)."""
    return t.to(torch.get_default_dtype())


def generator(seed):
    """A seeded generator on the device the model runs on (`--device`)."""
    return torch.Generator(device=torch.get_default_device()).manual_seed(seed)


def rope_tables(positions, head_dim, theta):
    """`ops::rope_tables`: (cos, sin), each (B, L, head_dim / 2), rotate-half convention."""
    inv_freq = theta ** -(torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)
    angles = real(positions)[..., None] * real(inv_freq)
    return angles.cos(), angles.sin()


def apply_rope(x, cos, sin):
    """`ops::apply_rope` on x (B, H, L, d)."""
    cos = torch.cat([cos, cos], -1).unsqueeze(1)
    sin = torch.cat([sin, sin], -1).unsqueeze(1)
    x1, x2 = x.chunk(2, -1)
    return x * cos + torch.cat([-x2, x1], -1) * sin


class RotaryQkv(nn.Module):
    """`ops::RotaryQkv`: q/k/v projections split into heads, RoPE on q and k."""

    def __init__(self, dim, heads, kv_heads, head_dim, bias):
        super().__init__()
        self.q_proj = Linear(dim, heads * head_dim, bias=bias)
        self.k_proj = Linear(dim, kv_heads * head_dim, bias=bias)
        self.v_proj = Linear(dim, kv_heads * head_dim, bias=bias)
        self.heads, self.kv_heads = heads, kv_heads

    def forward(self, q_in, kv_in, q_rope, k_rope):
        q = apply_rope(split_heads(self.q_proj(q_in), self.heads), *q_rope)
        k = apply_rope(split_heads(self.k_proj(kv_in), self.kv_heads), *k_rope)
        return q, k, split_heads(self.v_proj(kv_in), self.kv_heads)


class SiluMlp(nn.Module):
    """`ops::SiluMlp`: Linear -> SiLU -> (dropout: identity) -> Linear [-> SiLU]."""

    def __init__(self, d_in, hidden, d_out, silu_out):
        super().__init__()
        self.fc_in, self.fc_out = Linear(d_in, hidden), Linear(hidden, d_out)
        self.silu_out = silu_out

    def forward(self, x):
        y = self.fc_out(F.silu(self.fc_in(x)))
        return F.silu(y) if self.silu_out else y


# ---------------------------------------------------------------- config (config.rs) --


def load_config(preset, use_ava=None, state_init=None):
    """The preset's TOML plus the derived sizes of `VlaConfig`."""
    cfg = tomllib.loads((CONFIGS / f"{preset}.toml").read_text())
    cfg.setdefault("film", False)
    if use_ava is not None:
        cfg["use_ava"] = use_ava
    if state_init is not None:
        cfg["state_init"] = state_init
    grid = cfg["image_size"] // cfg["patch_size"]
    cfg["grid"] = grid
    cfg["visual_tokens"] = grid * grid * len(cfg["cameras"])
    cfg["action_tokens"] = cfg["chunk_len"] * cfg["action_dim"]
    cfg["vision_dim"] = sum(v["hidden"] for v in cfg["vision"])
    cfg["recurrent"] = cfg["use_ava"] or cfg["state_init"]
    return cfg


def prompt_len():
    """Tokens of the bench prompt under the word-level tokenizer (tokenizer.rs: lowercase,
    then HF `Whitespace` pre-tokenisation, `\\w+|[^\\w\\s]+`)."""
    return len(re.findall(r"\w+|[^\w\s]+", PROMPT.lower()))


def kept_count(visual_tokens, prune_ratio):
    """`vla::kept_count` (Rust's round: half away from zero)."""
    return min(max(math.floor((1.0 - prune_ratio) * visual_tokens + 0.5), 1), visual_tokens)


# ---------------------------------------------------------------- vision (vit.rs) -----


class ViTBlock(nn.Module):
    """`vit::Block`: pre-LN attention and MLP; DINOv2 LayerScale + erf GELU, SigLIP tanh
    GELU; optional OFT+ FiLM of the mean prompt embedding after attention."""

    def __init__(self, v, film_dim):
        super().__init__()
        d, eps, dino = v["hidden"], v.get("norm_eps", 1e-6), v["kind"] == "dinov2"
        self.norm1, self.norm2 = nn.LayerNorm(d, eps=eps), nn.LayerNorm(d, eps=eps)
        self.qkv, self.proj = Linear(d, 3 * d), Linear(d, d)
        self.fc1, self.fc2 = Linear(d, v["mlp_hidden"]), Linear(v["mlp_hidden"], d)
        ls = v.get("layer_scale_init", 1.0)
        self.ls1 = nn.Parameter(torch.full((d,), ls)) if dino else None
        self.ls2 = nn.Parameter(torch.full((d,), ls)) if dino else None
        self.film = nn.ModuleList([Linear(film_dim, d), Linear(film_dim, d)]) if film_dim else None
        self.heads, self.gelu = v["heads"], "none" if dino else "tanh"

    def forward(self, x, language):
        b, l, d = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, l, 3, self.heads, d // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        a = self.proj(merge_heads(attention(q, k, v)))
        x = x + (a * self.ls1 if self.ls1 is not None else a)
        if self.film is not None and language is not None:
            scale, shift = self.film
            x = x * (scale(language) + 1.0).unsqueeze(1) + shift(language).unsqueeze(1)
        h = self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate=self.gelu))
        return x + (h * self.ls2 if self.ls2 is not None else h)


class ViT(nn.Module):
    """`vit::Vit`: patch embedding as a matmul over flattened patches, prefix tokens
    (DINOv2: CLS + registers), blocks up to the second-to-last, prefix dropped."""

    def __init__(self, v, image_size, patch, film_dim):
        super().__init__()
        d, dino = v["hidden"], v["kind"] == "dinov2"
        self.patch, self.prefix_tokens = patch, 1 + v.get("registers", 0) if dino else 0
        self.patch_embed = Linear(3 * patch * patch, d)
        self.prefix = nn.Parameter(torch.randn(1, self.prefix_tokens, d) * 0.02) if dino else None
        self.pos_embed = nn.Parameter(torch.randn(1, (image_size // patch) ** 2, d) * 0.02)
        self.blocks = nn.ModuleList(ViTBlock(v, film_dim) for _ in range(v["layers"] - 1))
        mean, std = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)) if dino else ((0.5,) * 3,) * 2
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1))

    def forward(self, pixels, language):
        n, c, h, w = pixels.shape
        p = self.patch
        x = (pixels - self.mean) / self.std
        x = x.reshape(n, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
        x = self.patch_embed(x.reshape(n, (h // p) * (w // p), c * p * p)) + self.pos_embed
        if self.prefix is not None:
            x = torch.cat([self.prefix.expand(n, -1, -1), x], 1)
        for block in self.blocks:
            x = block(x, language)
        return x[:, self.prefix_tokens :]


class VisionProjector(nn.Module):
    """`projector::VisionProjector`: fc1 -> GELU -> fc2 -> GELU -> fc3."""

    def __init__(self, vision_dim, hidden, d):
        super().__init__()
        self.fc1, self.fc2, self.fc3 = Linear(vision_dim, hidden), Linear(hidden, d), Linear(d, d)

    def forward(self, x):
        return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))


class ProprioProjector(nn.Module):
    """`projector::ProprioProjector`: fc1 -> GELU -> fc2, one token."""

    def __init__(self, proprio_dim, d):
        super().__init__()
        self.fc1, self.fc2 = Linear(proprio_dim, d), Linear(d, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


# ---------------------------------------------------------------- LLM (llm.rs) --------


class DecoderLayer(nn.Module):
    """`llm::DecoderLayer`: RMSNorm, GQA self-attention with RoPE and the shared additive
    bias, RMSNorm, SwiGLU MLP."""

    def __init__(self, c):
        super().__init__()
        d, hd = c["hidden"], c["hidden"] // c["heads"]
        self.qkv = RotaryQkv(d, c["heads"], c["kv_heads"], hd, c.get("qkv_bias", False))
        self.o_proj = Linear(c["heads"] * hd, d, bias=False)
        self.gate_proj = Linear(d, c["mlp_hidden"], bias=False)
        self.up_proj = Linear(d, c["mlp_hidden"], bias=False)
        self.down_proj = Linear(c["mlp_hidden"], d, bias=False)
        self.input_layernorm = nn.RMSNorm(d, eps=c["rms_eps"])
        self.post_attention_layernorm = nn.RMSNorm(d, eps=c["rms_eps"])
        self.n_rep = c["heads"] // c["kv_heads"]

    def forward(self, x, rope, bias, rows=slice(None)):
        """`rows`: the rows computed (queries, residual, MLP); keys and values use all."""
        h = self.input_layernorm(x)
        q_rope = tuple(t[:, rows] for t in rope)
        q, k, v = self.qkv(h[:, rows], h, q_rope, rope)
        k, v = k.repeat_interleave(self.n_rep, 1), v.repeat_interleave(self.n_rep, 1)  # repeat_kv
        bias = bias[:, :, rows] if bias is not None else None
        x = x[:, rows] + self.o_proj(merge_heads(attention(q, k, v, bias)))
        h = self.post_attention_layernorm(x)
        return x + self.down_proj(F.silu(self.gate_proj(h)) * self.up_proj(h))


class Llm(nn.Module):
    """`llm::Llm`: embeddings, the decoder stack (bidirectional), final RMSNorm; also
    returns the raw output of layer `tap` (the recurrent state's source). Both outputs are
    the rows `read` (a slice); the last layer computes only those."""

    def __init__(self, c):
        super().__init__()
        self.embed_tokens = nn.Embedding(c["vocab_size"], c["hidden"])
        nn.init.normal_(self.embed_tokens.weight, std=0.02)
        self.layers = nn.ModuleList(DecoderLayer(c) for _ in range(c["layers"]))
        self.norm = nn.RMSNorm(c["hidden"], eps=c["rms_eps"])
        self.head_dim, self.theta = c["hidden"] // c["heads"], c["rope_theta"]

    def forward(self, x, positions, bias, tap, read):
        rope = rope_tables(positions, self.head_dim, self.theta)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x, rope, bias, read if i == last else slice(None))
            if i == tap:
                tapped = x if i == last else x[:, read]
        return self.norm(x), tapped


# ---------------------------------------------------------------- AVA (ava.rs) --------


def sincos_2d(grid, cameras, dim):
    """`ava::sincos_2d` (interleaved): sin at even, cos at odd channels, row + col per patch,
    repeated per camera."""
    c = torch.arange(dim)
    freq = 10000.0 ** -((c // 2).double() / (dim // 2))
    pos = torch.arange(grid, dtype=torch.float64)[:, None] * freq
    one = torch.where(c % 2 == 0, pos.sin(), pos.cos())  # (grid, dim)
    table = (one[:, None, :] + one[None, :, :]).reshape(grid * grid, dim)
    return real(table.repeat(cameras, 1))


def release_rope(start, length, head_dim, theta):
    """`ava::Rope`: (cos, sin) (L, head_dim), channel c at frequency index c mod head_dim/2."""
    inv_freq = 1.0 / theta ** (torch.arange(0, head_dim, 2) / head_dim)
    angles = torch.outer(real(torch.arange(start, start + length)), inv_freq.repeat(2))
    return angles.cos(), angles.sin()


def apply_release_rope(x, rope):
    """`ava::Rope::apply`: each even/odd pair turned as x * cos + (-odd, even) * sin."""
    pairs = x.unflatten(-1, (-1, 2))
    turned = torch.stack([-pairs[..., 1], pairs[..., 0]], -1).flatten(-2)
    return x * rope[0] + turned * rope[1]


class NormedAttention(nn.Module):
    """`ava::NormedAttention`: pre-LN (query and context) MHA, optional RoPE, residual."""

    def __init__(self, dim, heads):
        super().__init__()
        self.pre_norm, self.context_norm = nn.LayerNorm(dim, eps=1e-6), nn.LayerNorm(dim, eps=1e-6)
        self.q_proj, self.k_proj, self.v_proj = Linear(dim, dim), Linear(dim, dim), Linear(dim, dim)
        self.out_proj, self.heads = Linear(dim, dim), heads

    def forward(self, query, context, ropes):
        q_in, kv_in = self.pre_norm(query), self.context_norm(context)
        q = split_heads(self.q_proj(q_in), self.heads)
        k = split_heads(self.k_proj(kv_in), self.heads)
        v = split_heads(self.v_proj(kv_in), self.heads)
        if ropes is not None:
            q, k = apply_release_rope(q, ropes[0]), apply_release_rope(k, ropes[1])
        return query + self.out_proj(merge_heads(attention(q, k, v)))


class AvaModule(nn.Module):
    """`ava::AvaModule`: encoders, FiLM from the mean language token, cross-attention to the
    encoded state, self-attention to the image tokens, FFN, score head -> omega."""

    def __init__(self, cfg):
        super().__init__()
        a, d = cfg["ava"], cfg["llm"]["hidden"]
        dp, eh = a["dim"], a["encoder_hidden"]
        self.image2embed = SiluMlp(d, eh, dp, False)
        self.text2embed = SiluMlp(d, eh, dp, True)
        self.action2embed = SiluMlp(d, eh, dp, True)
        self.inject_text = SiluMlp(dp, 4 * dp, 2 * dp, False)
        self.inject_action = NormedAttention(dp, a["heads"])
        self.self_attn = NormedAttention(dp, a["heads"])
        self.ffn_norm, self.ffn = nn.LayerNorm(dp, eps=1e-6), SiluMlp(dp, 2 * dp, dp, False)
        self.head_norm, self.head_proj = nn.LayerNorm(dp, eps=1e-5), Linear(dp, 2, bias=False)
        self.register_buffer("pos_embed", sincos_2d(cfg["grid"], len(cfg["cameras"]), dp))
        sink = torch.zeros(cfg["visual_tokens"])
        sink[list(a.get("sink_tokens", []))] = 1.0
        self.register_buffer("sink_mask", sink)
        l_i, l_a, hd = cfg["visual_tokens"], cfg["action_tokens"], dp // a["heads"]
        self.image_rope = release_rope(0, l_i, hd, a["rope_theta"])
        self.state_rope = release_rope(l_i + a.get("key_position_offset", 38), l_a, hd, a["rope_theta"])
        self.a, self.cameras = a, len(cfg["cameras"])

    def forward(self, visual, language, language_mask, r_prev, tau):
        a, dp = self.a, self.a["dim"]
        z_img = self.image2embed(visual) + self.pos_embed
        mask = language_mask.unsqueeze(2)
        txt_mean = (self.text2embed(language) * mask).sum(1) / mask.sum(1)
        film = self.inject_text(txt_mean)
        x = z_img * (film[:, None, :dp] + 1.0) + film[:, None, dp:]
        x = self.inject_action(x, self.action2embed(r_prev), (self.image_rope, self.state_rope))
        self_rope = (self.image_rope, self.image_rope) if self.cameras > 1 else None
        x = self.self_attn(x, z_img, self_rope)
        x = x + self.ffn(self.ffn_norm(x))
        rho = (self.head_proj(self.head_norm(x)) / tau).softmax(-1)
        omega = rho[..., 0] * a["s_pos"] + rho[..., 1] * a["s_neg"] + a["bias"]
        return omega + F.relu(1.0 - omega).detach() * self.sink_mask  # sink clamp omega >= 1


# ---------------------------------------------------------------- action head ---------


class ActionHead(nn.Module):
    """`action_head::ActionHead`: MLPResNet over (B, L_c, D * d) -> (B, L_c, D)."""

    def __init__(self, cfg):
        super().__init__()
        inp, h = cfg["action_dim"] * cfg["llm"]["hidden"], cfg["action_head"]["hidden"]
        self.layer_norm1, self.fc1 = nn.LayerNorm(inp), Linear(inp, h)
        blocks = range(cfg["action_head"]["blocks"])  # mlp_resnet_blocks.N.ffn: LN, Linear
        self.blocks = nn.ModuleList(nn.Sequential(nn.LayerNorm(h), Linear(h, h)) for _ in blocks)
        self.layer_norm2, self.fc2 = nn.LayerNorm(h), Linear(h, cfg["action_dim"])
        self.chunk_len = cfg["chunk_len"]

    def forward(self, hid):
        b, _, d = hid.shape
        x = F.relu(self.fc1(self.layer_norm1(hid.reshape(b, self.chunk_len, -1))))
        for block in self.blocks:
            x = x + F.relu(block(x))
        return self.fc2(self.layer_norm2(x))


# ---------------------------------------------------------------- the step (vla.rs) ---


class Vla(nn.Module):
    """`vla::Vla`: one policy step for a batch, tensors in and out."""

    def __init__(self, cfg, bos=1, eos=2):
        super().__init__()
        d = cfg["llm"]["hidden"]
        film = d if cfg["film"] else None
        self.branches = nn.ModuleList(
            ViT(v, cfg["image_size"], cfg["patch_size"], film) for v in cfg["vision"]
        )
        self.projector = VisionProjector(cfg["vision_dim"], cfg["projector_hidden"], d)
        self.proprio_projector = ProprioProjector(cfg["proprio_dim"], d)
        self.llm = Llm(cfg["llm"])
        self.action_head = ActionHead(cfg)
        self.ava = AvaModule(cfg) if cfg["use_ava"] else None
        recurrent = cfg["recurrent"]
        self.state_mlp = SiluMlp(d, cfg["ava"]["state_mlp_hidden"], d, False) if recurrent else None
        self.cfg, self.special = cfg, torch.tensor([bos, eos])

    def visual_tokens(self, pixels, prompt, prompt_mask):
        """z_I: (B, L_I, d), cameras in order; FiLM reads the mean real prompt embedding."""
        b, cams, c, h, w = pixels.shape
        language = None
        if self.cfg["film"]:
            m = prompt_mask.unsqueeze(2)
            mean = (prompt * m).sum(1) / prompt_mask.sum(1, keepdim=True).clamp(min=1.0)
            language = mean.repeat_interleave(cams, 0)
        pixels = pixels.reshape(b * cams, c, h, w)
        feats = torch.cat([vit(pixels, language) for vit in self.branches], 2)
        return self.projector(feats.reshape(b, self.cfg["visual_tokens"], self.cfg["vision_dim"]))

    def sequence(self, visual, proprio, prompt, r_prev):
        """[BOS][visual][proprio][prompt][placeholders][EOS]."""
        b = visual.shape[0]
        bos, eos = self.llm.embed_tokens(self.special).unsqueeze(0).expand(b, 2, -1).unbind(1)
        holders = r_prev if self.cfg["state_init"] else torch.zeros_like(r_prev)
        proprio = self.proprio_projector(proprio)[:, None]
        return torch.cat([bos[:, None], visual, proprio, prompt, holders, eos[:, None]], 1)

    def forward(self, pixels, proprio, prompt_ids, r_prev, tau, prune_ratio):
        """Returns (actions (B, L_c, D), omega (B, L_I) or None, r (B, L_A, d) or None,
        seq_len). Prompts share one length here, so there is no padding mask."""
        cfg, b, ls = self.cfg, prompt_ids.shape[0], prompt_ids.shape[1]
        l_i, l_a = cfg["visual_tokens"], cfg["action_tokens"]
        prompt = self.llm.embed_tokens(prompt_ids)
        prompt_mask = torch.ones(b, ls)
        visual = self.visual_tokens(pixels, prompt, prompt_mask)
        omega = None
        if self.ava is not None:  # the language tokens: [BOS][prompt][EOS]
            bos, eos = self.llm.embed_tokens(self.special).unsqueeze(0).expand(b, 2, -1).unbind(1)
            language = torch.cat([bos[:, None], prompt, eos[:, None]], 1)
            omega = self.ava(visual, language, torch.ones(b, ls + 2), r_prev, tau)
        keep = kept_count(l_i, prune_ratio)
        kept, kept_omega = torch.arange(l_i).expand(b, l_i), omega
        if keep < l_i:  # select_tokens: top-k by omega, ties to the lower index, ascending
            order = torch.sort(omega, dim=1, descending=True, stable=True).indices
            kept = order[:, :keep].sort(dim=1).values
            visual = visual.gather(1, kept[..., None].expand(-1, -1, visual.shape[2]))
            kept_omega = omega.gather(1, kept)
        x = self.sequence(visual, proprio, prompt, r_prev)
        seq_len = x.shape[1]
        tail = torch.arange(2 + l_i, 2 + l_i + ls + l_a + 1).expand(b, -1)
        positions = torch.cat([torch.zeros(b, 1, dtype=torch.long), 1 + kept,
                               torch.full((b, 1), 1 + l_i), tail], 1)
        bias = attention_bias(kept_omega, keep, seq_len) if omega is not None else None
        s = 1 + keep + ls  # one to the left of the first placeholder
        read = slice(s, s + l_a)  # the rows the action head and B read
        last, tapped = self.llm(x, positions, bias, cfg["ava"]["state_layer"], read)
        actions = self.action_head(last)
        r = self.state_mlp(tapped) if self.state_mlp is not None else None
        return actions, omega, r, seq_len


def attention_bias(kept_omega, keep, seq_len):
    """`vla::attention_bias` without padding: (B, 1, L, L), log omega_j on the visual key
    columns 1..1+keep, except on the diagonal (a token's weight on itself is 1)."""
    b = kept_omega.shape[0]
    log_w = kept_omega.clamp(min=1e-12).log()
    cols = torch.cat([torch.zeros(b, 1), log_w, torch.zeros(b, seq_len - 1 - keep)], 1)
    off_diagonal = 1.0 - torch.eye(seq_len)
    return (off_diagonal * cols[:, None, :]).unsqueeze(1)


# ---------------------------------------------------------------- benchmark -----------


def random_observation(cfg, gen, batch=1):
    """`batch` observations as the policy receives them: HWC u8 images, proprio, prompt ids."""
    s, cams = cfg["image_size"], len(cfg["cameras"])
    return {
        "images": torch.randint(0, 256, (batch, cams, s, s, 3), dtype=torch.uint8, generator=gen),
        "proprio": torch.rand(batch, cfg["proprio_dim"], generator=gen) * 2 - 1,
        "prompt_ids": torch.randint(
            4, cfg["llm"]["vocab_size"], (batch, prompt_len()), generator=gen
        ),
    }


def policy_step(model, obs, r_prev, prune_ratio):
    """`VlaModel::step_batch` for a batch of observations: u8 HWC -> f32 CHW in [0, 1],
    the forward, and the read-back of actions and omega. Returns (r, seq_len)."""
    pixels = real(obs["images"].permute(0, 1, 4, 2, 3)).div(255.0)
    tau = model.cfg["ava"]["tau"]
    actions, omega, r, seq_len = model(
        pixels, obs["proprio"], obs["prompt_ids"], r_prev, tau, prune_ratio
    )
    actions.tolist()
    if omega is not None:
        omega.tolist()
    return (r if r is not None else r_prev), seq_len


class StepTimer:
    """bench::StepTimer: one row's steps (state carried), timed one at a time."""

    def __init__(self, model, obs, ratio, warmup=3):
        self.model, self.obs, self.ratio, self.times = model, obs, ratio, []
        batch = obs["proprio"].shape[0]
        self.r = torch.zeros(batch, model.cfg["action_tokens"], model.cfg["llm"]["hidden"])
        for _ in range(warmup):
            self.r, _ = policy_step(model, obs, self.r, ratio)

    def step(self):
        f0, t0 = FLOPS[0], time.perf_counter()
        self.r, self.seq_len = policy_step(self.model, self.obs, self.r, self.ratio)
        self.times.append(time.perf_counter() - t0)
        self.flops = FLOPS[0] - f0

    def row(self):
        ms = statistics.median(self.times) * 1e3
        gflops = self.flops / 1e9
        return {"batch": self.obs["proprio"].shape[0], "ava": self.model.cfg["use_ava"],
                "prune_ratio": self.ratio, "seq_len": self.seq_len,
                "gflops_per_step": gflops, "step_ms_median": ms,
                "achieved_gflops": gflops / (ms / 1e3), "step_ms_min": min(self.times) * 1e3}


def bench_rows(preset, iters, batch=1):
    """bench::run: both models built, then rounds of one step per row (the rows take
    turns, so that they share the machine's drift). Returns (rows, parameters, AVA over
    OFT: the median of the rounds' ratios of the unpruned AVA step to the OFT step)."""
    obs = random_observation(load_config(preset), generator(0), batch)
    models = []
    for ava in (True, False):
        torch.manual_seed(0)
        models.append(Vla(load_config(preset, use_ava=ava, state_init=ava)).eval())
    params = sum(p.numel() for p in models[0].parameters())
    with torch.inference_mode():
        timers = [StepTimer(models[0], obs, r) for r in PRUNE_RATIOS]
        timers.append(StepTimer(models[1], obs, PRUNE_RATIOS[0]))
        for _ in range(max(iters, 1)):
            for timer in timers:
                timer.step()
    ava_over_oft = statistics.median(a / o for a, o in zip(timers[0].times, timers[-1].times))
    return [t.row() for t in timers], params, ava_over_oft


# ---------------------------------------------------------------- training row --------


def detached_before(t, detach_after):
    """`loss::detached_before`: is the state entering step t detached?"""
    return detach_after > 0 and t > 0 and t % detach_after == 0


def train_window(model, steps, detach_after, lambda_omega=1.0, omega_target=0.6):
    """`loss::run_window`: unroll from r = 0; per step L1 on the chunk + lambda * L_omega;
    one backward per gradient segment (no gradient crosses a detach)."""
    cfg = model.cfg
    b = steps[0]["pixels"].shape[0]
    r = torch.zeros(b, cfg["action_tokens"], cfg["llm"]["hidden"])
    segment = []
    for t, s in enumerate(steps):
        if detached_before(t, detach_after):
            torch.stack(segment).sum().backward()
            segment, r = [], r.detach()
        inputs = (s["pixels"], s["proprio"], s["prompt_ids"])
        actions, omega, r_next, _ = model(*inputs, r, cfg["ava"]["tau"], 0.0)
        loss = (actions - s["target"]).abs().mean()
        if omega is not None:
            loss = loss + lambda_omega * (omega.mean(1) - omega_target).abs().mean()
        segment.append(loss)
        r = r_next if r_next is not None else r
    torch.stack(segment).sum().backward()


def current_rss_mb():
    """Resident set size now (Linux /proc), or None elsewhere."""
    try:
        return int(re.search(r"VmRSS:\s+(\d+)", Path("/proc/self/status").read_text())[1]) / 1024
    except (OSError, TypeError):
        return None


def train_row(preset, window, batch, detach_after, iters):
    """Median seconds of one optimiser step (window forward + backward + clip + AdamW);
    peak RSS is the process's (ru_maxrss), next to the RSS before the model was built."""
    rss_before = current_rss_mb()
    torch.manual_seed(0)
    cfg = load_config(preset, use_ava=True, state_init=True)
    model = Vla(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=0.01)
    gen, s, cams = generator(1), cfg["image_size"], len(cfg["cameras"])
    vocab = cfg["llm"]["vocab_size"]
    steps = [{
        "pixels": torch.rand(batch, cams, 3, s, s, generator=gen),
        "proprio": torch.rand(batch, cfg["proprio_dim"], generator=gen) * 2 - 1,
        "prompt_ids": torch.randint(4, vocab, (batch, prompt_len()), generator=gen),
        "target": torch.rand(batch, cfg["chunk_len"], cfg["action_dim"], generator=gen) * 2 - 1,
    } for _ in range(window)]
    times = []
    for i in range(iters + 1):  # the first step is warm-up
        f0, t0 = FLOPS[0], time.perf_counter()
        opt.zero_grad(set_to_none=True)
        train_window(model, steps, detach_after)
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if i > 0:
            times.append(time.perf_counter() - t0)
        fwd = FLOPS[0] - f0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"preset": preset, "window": window, "batch": batch, "detach_after": detach_after,
            "forward_gflops_per_window": fwd / 1e9, "step_s_median": statistics.median(times),
            "peak_rss_mb": rss_mb, "rss_before_mb": rss_before}


# ---------------------------------------------------------------- CLI -----------------


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="quickstart", help="configs/models/PRESET.toml")
    p.add_argument("--iters", type=int, default=10, help="timed steps per row (median)")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sdpa", action="store_true", help="F.scaled_dot_product_attention")
    p.add_argument("--policy-batch", type=int, default=1,
                   help="episodes stepped together in the policy rows (avavla bench --batch)")
    p.add_argument("--train-preset", default="quickstart", help="preset of the training row")
    p.add_argument("--train-iters", type=int, default=5, help="timed optimiser steps (0: skip)")
    p.add_argument("--window", type=int, default=6, help="TBPTT window T")
    p.add_argument("--batch", type=int, default=4, help="windows per optimiser step")
    p.add_argument("--detach-after", type=int, default=2, help="TrainConfig::detach_after")
    p.add_argument("--device", default="cpu", help="where the model runs: cpu, cuda, cuda:N")
    p.add_argument("--dtype", default="f32", choices=["f32", "bf16"],
                   help="dtype of the weights and activations")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.set_default_device(args.device)
    torch.set_default_dtype({"f32": torch.float32, "bf16": torch.bfloat16}[args.dtype])
    USE_SDPA[0] = args.sdpa

    rows, params, ava_over_oft = bench_rows(args.preset, args.iters, args.policy_batch)
    report = {"preset": args.preset, "params": params, "threads": args.threads,
              "torch": torch.__version__, "attention": "sdpa" if args.sdpa else "explicit",
              "device": args.device, "dtype": args.dtype,
              "ava_over_oft": ava_over_oft, "rows": rows}
    if args.device.startswith("cuda"):
        report["gpu_peak_memory_gb"] = torch.cuda.max_memory_allocated() / 1e9
    if args.train_iters > 0:
        report["train"] = train_row(
            args.train_preset, args.window, args.batch, args.detach_after, args.train_iters
        )
    if args.json:
        print(json.dumps(report))
        return
    print(f"preset {args.preset} (torch {torch.__version__}, {args.threads} threads, "
          f"{report['attention']} attention, {params} parameters; AVA over OFT "
          f"{ava_over_oft:.3f}x, the rows taking turns)")
    print(f"{'ava':>5} {'prune':>6} {'seq_len':>8} {'GFLOP/step':>12} {'step ms':>12} "
          f"{'GFLOP/s':>10}")
    for r in rows:
        print(f"{str(r['ava']).lower():>5} {r['prune_ratio']:>6.2f} {r['seq_len']:>8} "
              f"{r['gflops_per_step']:>12.4f} {r['step_ms_median']:>12.2f} "
              f"{r['achieved_gflops']:>10.1f}")
    if "train" in report:
        t = report["train"]
        print(f"train {t['preset']}: window {t['window']} x batch {t['batch']} (detach after "
              f"{t['detach_after']}), AdamW: {t['step_s_median']:.3f} s/step median, forward "
              f"{t['forward_gflops_per_window']:.3f} GFLOP/window, "
              f"peak RSS {t['peak_rss_mb']:.0f} MB "
              f"({t['rss_before_mb'] or 0:.0f} MB before the model was built)")


if __name__ == "__main__":
    sys.exit(main())
