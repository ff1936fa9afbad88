"""A lean decoder for Llama-architecture models (SmolLM2 and the like), used to sample demonstrations.

For a small model on a CPU, much of transformers' decode step is not its matrix products but per-step bookkeeping: the
KV cache is re-concatenated every step, a 4-D mask is rebuilt, every module is a Python call
(`bench/encoder_latency.md`). This forward keeps the KV cache in preallocated tensors written in place,
fuses the q/k/v and gate/up projections into one matrix each, and calls the attention kernel directly. It computes what
the model computes (the equivalence is tested against transformers), with different rounding: a decoder is part of the
demos' cache key.

The extractor (the transformers model) gives the vectors' hidden states, except for the methods that read the
states of the forwards that sampled the demos (`read="generation"`): those are this decoder's final-layer states.
"""

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from transformers import PreTrainedModel
from transformers.models.llama.modeling_llama import apply_rotary_pos_emb

VERSION = "llama-decoder-v3"  # names its rounding in the demos' cache key; bump when that changes

# Rows per matrix product: up to 32, oneDNN's bfloat16 kernels give each row the bits it gets alone (above,
# another kernel rounds differently), so batches can share products without changing each other's results.
ROW_BLOCK = 32
# Fewest rows per matrix product: MKL's float32 GEMM (in its strict mode) gives a row the same bits in any block
# of 4 rows or more, but takes other kernels for 1-3 rows; a smaller product is padded to this many.
MIN_ROWS = 4

# Extra positions allocated whenever the cache must grow, so that it grows rarely.
_GROWTH = 128


def supports(model: PreTrainedModel) -> bool:
    """Whether `model` is a Llama whose every part this decoder implements."""
    config = model.config
    return (
        config.model_type == "llama"
        and config.hidden_act == "silu"
        and not getattr(config, "attention_bias", False)
        and not getattr(config, "mlp_bias", False)
    )


class KVCache:
    """Keys and values of every layer, [rows, kv heads, capacity, head dim], the first `length` positions used."""

    def __init__(self, keys: list[torch.Tensor], values: list[torch.Tensor], length: int) -> None:
        self.keys, self.values, self.length = keys, values, length

    def reserve(self, extra: int) -> None:
        """Room for `extra` more positions."""
        capacity = self.keys[0].shape[2]
        if self.length + extra <= capacity:
            return
        grow = self.length + extra + _GROWTH - capacity

        def grown(t: torch.Tensor) -> torch.Tensor:
            return torch.cat([t, t.new_zeros(t.shape[0], t.shape[1], grow, t.shape[3])], 2)

        self.keys = [grown(t) for t in self.keys]
        self.values = [grown(t) for t in self.values]

    def batch_select_indices(self, index: torch.Tensor) -> None:
        self.keys = [t[index] for t in self.keys]
        self.values = [t[index] for t in self.values]

    def batch_repeat_interleave(self, repeats: int) -> None:
        self.keys = [t.repeat_interleave(repeats, 0) for t in self.keys]
        self.values = [t.repeat_interleave(repeats, 0) for t in self.values]

    def __deepcopy__(self, memo: dict) -> "KVCache":
        return KVCache([t.clone() for t in self.keys], [t.clone() for t in self.values], self.length)


@dataclass(frozen=True)
class _Layer:
    input_norm: torch.Tensor
    qkv: torch.Tensor  # q, k and v projections stacked: one matrix product
    out: torch.Tensor
    post_norm: torch.Tensor
    gate_up: torch.Tensor  # gate and up projections stacked
    down: torch.Tensor


@dataclass
class DecoderOutput:
    logits: torch.Tensor  # [rows, 1, vocab]: at each row's last position
    cache: KVCache
    states: torch.Tensor  # [rows, hidden]: the final layer's state (after the final norm) at each row's last position


class LlamaDecoder:
    """Forward of a Llama causal LM in `dtype`, called like the transformers model by the sampling loop:
    `decoder(input_ids=, attention_mask=, position_ids=, cache=)` gives the last position's logits and the cache."""

    def __init__(self, model: PreTrainedModel, dtype: torch.dtype) -> None:
        if not supports(model):
            raise ValueError(
                f"{model.config.model_type} model: not a Llama this decoder implements (use the transformers decoder)"
            )
        config = model.config
        self.dtype = dtype
        self.heads = config.num_attention_heads
        self.kv_heads = config.num_key_value_heads
        self.head_dim = getattr(config, "head_dim", None) or config.hidden_size // self.heads
        self.eps = config.rms_norm_eps
        base = model.model

        def cast(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(dtype).contiguous()

        self.embed = cast(base.embed_tokens.weight)
        self.rotary = base.rotary_emb  # HF's own: every RoPE variant (scaling types) as the model defines it
        self.layers = [
            _Layer(
                cast(layer.input_layernorm.weight),
                cast(torch.cat([attn.q_proj.weight, attn.k_proj.weight, attn.v_proj.weight])),
                cast(attn.o_proj.weight),
                cast(layer.post_attention_layernorm.weight),
                cast(torch.cat([layer.mlp.gate_proj.weight, layer.mlp.up_proj.weight])),
                cast(layer.mlp.down_proj.weight),
            )
            for layer, attn in ((layer, layer.self_attn) for layer in base.layers)
        ]
        self.norm = cast(base.norm.weight)
        self.lm_head = self.embed if model.lm_head.weight is base.embed_tokens.weight else cast(model.lm_head.weight)

    def _rms_norm(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        # As transformers does it: the statistics in float32, the scale in the model's dtype.
        x32 = x.float()
        return weight * (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)).to(x.dtype)

    def empty_cache(self, rows: int, capacity: int) -> KVCache:
        shape = (rows, self.kv_heads, capacity, self.head_dim)
        return KVCache(
            [self.embed.new_zeros(shape) for _ in self.layers], [self.embed.new_zeros(shape) for _ in self.layers], 0
        )

    def __call__(self, **request: object) -> DecoderOutput:
        """One forward, with a transformers model's arguments (`input_ids`, `attention_mask`, `position_ids`,
        `cache`; `use_cache` and `logits_to_keep` are implied): the logits at each row's last position."""
        return self.forward_many([request])[0]

    @torch.inference_mode()
    def forward_many(self, requests: list[dict]) -> list[DecoderOutput]:
        """Several batches' forwards at once. Everything but attention runs over all their tokens together (the
        products in blocks of `ROW_BLOCK` rows); attention runs per batch, over its own cache, with the shapes it
        has alone. So where `rows_independent`, each batch gets exactly what it would alone.

        Padding (the left pads of rows that feed fewer tokens) is skipped: only attention sees its place, with
        zero keys and values, which the mask hides from every real token."""
        steps = [self._begin(**request) for request in requests]
        sizes = [len(s.tokens) for s in steps]
        hidden = F.embedding(torch.cat([s.tokens for s in steps]), self.embed)
        cos, sin = torch.cat([s.cos for s in steps]), torch.cat([s.sin for s in steps])
        q_size, kv_size = self.heads * self.head_dim, self.kv_heads * self.head_dim
        for i, layer in enumerate(self.layers):
            q, k, v = self._linear(self._rms_norm(hidden, layer.input_norm), layer.qkv).split(
                [q_size, kv_size, kv_size], -1
            )
            q, k = apply_rotary_pos_emb(
                q.unflatten(-1, (-1, self.head_dim)), k.unflatten(-1, (-1, self.head_dim)), cos, sin
            )
            parts = zip(steps, q.split(sizes), k.split(sizes), v.split(sizes), strict=True)
            attended = torch.cat([self._attend(s, i, *qkv) for s, *qkv in parts])
            hidden = hidden + self._linear(attended, layer.out)
            gate, up = self._linear(self._rms_norm(hidden, layer.post_norm), layer.gate_up).chunk(2, -1)
            hidden = hidden + self._linear(F.silu(gate) * up, layer.down)
        offsets = torch.tensor([0, *sizes[:-1]]).cumsum(0)
        lasts = torch.cat([s.last + offset for s, offset in zip(steps, offsets.tolist(), strict=True)])
        states = self._rms_norm(hidden[lasts], self.norm)
        logits = self._linear(states, self.lm_head)
        outputs = []
        sizes = [s.rows for s in steps]
        for s, rows, state in zip(steps, logits.split(sizes), states.split(sizes), strict=True):
            s.cache.length += s.width
            outputs.append(DecoderOutput(rows.unsqueeze(1), s.cache, state))
        return outputs

    def _begin(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.Tensor | None = None,
        cache: KVCache | None = None,
        **_: object,  # use_cache, logits_to_keep: always on, always the last position
    ) -> "_Step":
        rows, width = input_ids.shape
        device = input_ids.device
        cache = cache if cache is not None else self.empty_cache(rows, width + _GROWTH)
        start, end = cache.length, cache.length + width
        if attention_mask is None:
            attention_mask = input_ids.new_ones(rows, end)
        if position_ids is None:
            position_ids = torch.arange(start, end, device=device).expand(rows, width)
        cache.reserve(width)
        # Each query sees the unpadded keys up to its own position, and always itself: a pad query would
        # otherwise see nothing at all, and its NaNs would reach the cache.
        query_at = torch.arange(start, end, device=device).unsqueeze(1)
        key_at = torch.arange(end, device=device).unsqueeze(0)
        mask = (attention_mask.bool()[:, None, None, :] & (key_at <= query_at)) | (key_at == query_at)
        cos, sin = (t.flatten(0, 1) for t in self.rotary(self.embed[:1], position_ids))
        new = attention_mask[:, start:end].bool().flatten()
        real = None if bool(new.all()) else new.nonzero().squeeze(1)
        tokens = input_ids.flatten()
        if real is not None:
            tokens, cos, sin = tokens[real], cos[real], sin[real]
        # where each row's last token (always real: pads are on the left) is among the real ones
        last = new.cumsum(0).view(rows, width)[:, -1] - 1
        return _Step(tokens, real, last, cos, sin, rows, width, start, cache, mask)

    def _attend(self, step: "_Step", layer: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Attention of one batch's real tokens ([tokens, heads, head dim] each) over its cache."""
        rows, width, start, end = step.rows, step.width, step.start, step.start + step.width
        v = v.unflatten(-1, (-1, self.head_dim))
        if step.real is not None:  # pads: zero queries, keys and values
            q, k, v = (t.new_zeros(rows * width, *t.shape[1:]).index_copy_(0, step.real, t) for t in (q, k, v))
        q, k, v = (t.view(rows, width, *t.shape[1:]).transpose(1, 2) for t in (q, k, v))
        keys, values = step.cache.keys[layer], step.cache.values[layer]
        keys[:, :, start:end] = k
        values[:, :, start:end] = v
        if width == 1:
            attended = self._attend_one(q, keys[:, :, :end], values[:, :, :end], step.mask)
        else:
            attended = F.scaled_dot_product_attention(
                q, keys[:, :, :end], values[:, :, :end], attn_mask=step.mask, enable_gqa=True
            )
        attended = attended.transpose(1, 2).reshape(rows * width, -1)
        return attended if step.real is None else attended[step.real]

    def _attend_one(
        self, q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Attention of one new token per row ([rows, heads, 1, head dim]) over the cache, as two batched products:
        a decode step's shape, where the fused CPU kernel costs several times as much (`bench/encoder_profile.md`).
        The scores and their softmax in float32, as that kernel accumulates them."""
        rows, heads, _, dim = q.shape
        group = heads // self.kv_heads  # query heads per key/value head
        scores = torch.matmul(q.reshape(rows, self.kv_heads, group, dim), keys.transpose(-1, -2)).float()
        scores = (scores * dim**-0.5).masked_fill(~mask, float("-inf"))
        weights = torch.softmax(scores, -1).to(values.dtype)
        return torch.matmul(weights, values).view(rows, heads, 1, dim)

    def _linear(self, rows: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """`rows @ weight.T` in blocks of `MIN_ROWS` to `ROW_BLOCK` rows (a short one padded with zero rows)."""
        if len(rows) < MIN_ROWS:
            return F.linear(torch.cat([rows, rows.new_zeros(MIN_ROWS - len(rows), rows.shape[1])]), weight)[: len(rows)]
        if len(rows) <= ROW_BLOCK:
            return F.linear(rows, weight)
        blocks = list(rows.split(ROW_BLOCK))
        if len(blocks[-1]) < MIN_ROWS:  # the last block takes rows from the one before: every block >= MIN_ROWS
            blocks[-2:] = list(torch.cat(blocks[-2:]).split([ROW_BLOCK - MIN_ROWS, len(blocks[-1]) + MIN_ROWS]))
        return torch.cat([F.linear(block, weight) for block in blocks])

    @functools.cached_property
    def rows_independent(self) -> bool:
        """Whether every step but attention gives a row the same bits in any block of up to `ROW_BLOCK` rows as
        alone: the products with each weight matrix (padded to `MIN_ROWS`), the norm and the activation. oneDNN's
        bfloat16 and MKL's strict-mode float32 kernels should hold, but it is the machine's kernels that decide, so
        it is checked here on random rows."""
        generator = torch.Generator().manual_seed(0)
        layer = self.layers[0]
        weights = (layer.qkv, layer.out, layer.gate_up, layer.down, self.lm_head)
        steps = [functools.partial(self._linear, weight=w) for w in weights]
        steps += [
            functools.partial(self._rms_norm, weight=layer.input_norm),
            lambda x: F.silu(x.chunk(2, -1)[0]) * x.chunk(2, -1)[1],
        ]
        widths = [layer.qkv.shape[1], layer.out.shape[1], layer.gate_up.shape[1], layer.down.shape[1]]
        widths += [self.lm_head.shape[1], layer.input_norm.shape[0], layer.gate_up.shape[0]]
        for step, width in zip(steps, widths, strict=True):
            rows = (3 * torch.randn(ROW_BLOCK + 2, width, generator=generator)).to(self.dtype)
            alone = torch.cat([step(rows[i : i + 1]) for i in range(8)])  # the first 8 rows, each on its own
            if not all(torch.equal(step(rows[:m])[:8], alone[: min(m, 8)]) for m in (2, 5, ROW_BLOCK, ROW_BLOCK + 2)):
                return False
        return True


@dataclass(frozen=True)
class _Step:
    """One batch's part of a forward."""

    tokens: torch.Tensor  # the real (unpadded) tokens, flattened
    real: torch.Tensor | None  # their places among rows x width; None: no padding
    last: torch.Tensor  # each row's last token, as an index into `tokens`
    cos: torch.Tensor  # the rotary embedding of each real token
    sin: torch.Tensor
    rows: int
    width: int
    start: int  # cache positions written: start .. start + width
    cache: KVCache
    mask: torch.Tensor
