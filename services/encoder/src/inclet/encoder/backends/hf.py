"""Hugging Face transformers backend: any causal LM given as a model id, a local directory or a GGUF file.

Generation is our own sampling loop rather than `generate()`, for three reasons: every row samples from its own
seeded generator (its random stream never depends on its batch), rows leave the batch as soon as they stop, and the
prompt prefix that all rows share (chat header and the template up to the instruction) is run once and reused.
"""

import copy
import logging
from collections import deque
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from transformers import PreTrainedModel
from transformers.cache_utils import DynamicCache

from inclet.encoder.backends import llama_decoder
from inclet.encoder.backends.base import (
    Generation,
    GenerationRequest,
    Sampling,
    SamplingUnsupported,
    TokenBoundaryError,
)
from inclet.encoder.backends.sources import LoadedModel, ModelSourceError

if TYPE_CHECKING:
    from inclet.encoder.backends.llamacpp_decoder import LlamaCppDecoder

log = logging.getLogger(__name__)

# Which forward samples: `llama` (this project's own decoder, Llama architectures only), `llamacpp` (llama.cpp over
# the model's GGUF file), `transformers` (any model), `auto` (the llama decoder where it applies, else transformers).
Decoder = Literal["auto", "llama", "llamacpp", "transformers"]

# The keyword arguments of one forward (a transformers model's, which the llama decoder takes too).
ForwardRequest = dict[str, object]
# A batch's decoding loop: yields forward requests, is sent their outputs, returns the batch's generations.
Decoding = Generator[ForwardRequest, object, list[Generation]]

# Most rows in a batch for which written text goes in with one forward (see `_generate_rows`).
WIDE_WRITE_ROWS = 16
# Likeliest tokens sorted to find a top-p nucleus (a wider one is sorted in full).
NUCLEUS_CANDIDATES = 256
# Prompt heads whose KV caches are kept (one per generation prompt in use: the methods have two).
PROMPT_HEADS_KEPT = 4


class TransformersLM:
    """`LanguageModel` over a transformers causal LM."""

    backend = "transformers"

    def __init__(
        self,
        loaded: LoadedModel,
        *,
        max_batch_rows: int = 64,
        generation_dtype: torch.dtype | None = None,
        decoder: Decoder = "auto",
        share_batches: bool = False,
        before_step: Callable[[], None] | None = None,
        max_new_tokens: int = 64,
    ) -> None:
        self.model: PreTrainedModel = loaded.model.eval()
        self.device = self.model.device
        # Decoding is memory-bound, so sampling can run on a lower-precision copy; hidden states for the
        # vectors always come from the model as loaded.
        dtype = generation_dtype or self.model.dtype
        self.sampler, self.decoder, decoded_by = _sampler(loaded, dtype, decoder, max_batch_rows, max_new_tokens)
        # Instructions decoded together come out bit for bit as alone where the decoder's row products do not
        # depend on their batch (`rows_independent` checks it on the host's kernels); other decoders may only share
        # them when allowed to, and then a sample may depend on its batch-mates.
        self._merge_forwards = isinstance(self.sampler, llama_decoder.LlamaDecoder) and self.sampler.rows_independent
        self.share_batches = share_batches and not self._merge_forwards
        # Part of the demos' cache key: each decoder rounds its own way.
        self.sampler_id = decoded_by + ("-shared" if self.share_batches else "")
        self.tokenizer = loaded.tokenizer
        self.name = loaded.name
        self.revision = loaded.revision
        text_config = self.model.config.get_text_config()
        self.hidden_size = int(text_config.hidden_size)
        self.num_layers = int(text_config.num_hidden_layers)
        self.max_batch_rows = max_batch_rows
        # Called before every decode step, on the thread that decodes: the service fits its thread count to the
        # cores free now there, as a long batch may start on a busy host and go on on an idle one.
        self._before_step = before_step
        self._pad_id = self.tokenizer.pad_token_id
        if self._pad_id is None:
            self._pad_id = self.tokenizer.eos_token_id or 0
        self._eos_ids = _eos_ids(self.model, self.tokenizer)
        self._prefixes: dict[tuple[int, ...], DynamicCache] = {}  # by head, the most recently used last

    def status(self) -> str | None:
        return None  # in process: ready once loaded

    def _tensor(self, data: list) -> torch.Tensor:
        return torch.tensor(data, device=self.device)

    # --- generation -----------------------------------------------------------------------------------------

    def render_prompt(self, prompt: str, response_prefix: str = "") -> str:
        """The text the model reads: a user message in the chat template (if the model has one), then the start
        of its answer. A chat template writes its special tokens out; without one, the tokenizer adds its own."""
        if self.tokenizer.chat_template:
            text = self.tokenizer.apply_chat_template(
                [{"role": "user", "content": prompt}], tokenize=False, add_generation_prompt=True
            )
            return text + response_prefix
        return prompt + "\n" + response_prefix

    def _prompt_ids(self, prompt: str, response_prefix: str) -> list[int]:
        text = self.render_prompt(prompt, response_prefix)
        return self.tokenizer(text, add_special_tokens=not self.tokenizer.chat_template).input_ids

    def _head_ids(self, prompt_head: str) -> list[int]:
        """Tokens of the head as a prompt of its own: their common prefix with a real prompt is the shared part."""
        return self._prompt_ids(prompt_head, "") if prompt_head else []

    @torch.inference_mode()
    def generate(self, request: GenerationRequest) -> list[Generation]:
        prompts, seeds, sampling, guide, abandon = (
            request.prompts, request.seeds, request.sampling, request.guide, request.abandon
        )  # fmt: skip
        copy_words, prefixes = request.copy_words, request.prefixes
        if request.keep_states and not isinstance(self.sampler, llama_decoder.LlamaDecoder):
            raise SamplingUnsupported(
                f"reading the states of the sampling forwards needs the llama decoder, and {self.sampler_id} samples "
                "here (INCLET_ENCODER_DECODER=llama, for a Llama-architecture model)"
            )
        # An instruction's n samples share its words: each distinct list is tokenised once.
        ids_of = {tuple(words): self.word_start_ids(words) for words in copy_words} if sampling.copy_bias else {}
        biased = [ids_of[tuple(words)] for words in copy_words] if ids_of else []
        biased += [[]] * (len(prompts) - len(biased))
        prompt_ids = [self._prompt_ids(p, prefix) for p, prefix in zip(prompts, prefixes, strict=True)]
        head_ids = self._head_ids(request.prompt_head)
        finished: list[str | None] = [None] * len(prompts)
        groups = self._groups(prompt_ids)
        jobs = []
        for rows in groups:

            def on_finish(row: int, text: str, rows: list[int] = rows) -> set[int]:
                finished[rows[row]] = prefixes[rows[row]] + text
                gone = set(abandon(finished)) if abandon else set()
                return {k for k, r in enumerate(rows) if r in gone}

            def guide_row(row: int, text: str, sampled: int, rows: list[int] = rows) -> bool | str:
                return guide(prefixes[rows[row]] + text, sampled)

            group_seeds = [seeds[r] for r in rows]
            jobs.append(
                self._generate_rows(
                    [prompt_ids[r] for r in rows],
                    head_ids,
                    group_seeds,
                    request.max_new_tokens,
                    sampling,
                    guide_row,
                    on_finish,
                    [biased[r] for r in rows],
                    request.keep_states,
                )
            )
        results: list[Generation] = [Generation("", 0, False)] * len(prompts)
        for rows, generations in zip(groups, self._run(jobs, [len(rows) for rows in groups]), strict=True):
            for r, g in zip(rows, generations, strict=True):
                ends = tuple(len(prefixes[r]) + end for end in g.token_ends)
                results[r] = Generation(prefixes[r] + g.text, g.n_tokens, g.complete, g.states, g.tokens, ends)
        return results

    def word_start_ids(self, words: Sequence[str]) -> list[int]:
        """The tokens that start `words` as the model may write them: as given and in lower case, after a space
        or not (what a copy bias raises)."""
        forms = {form for w in words for form in (w, " " + w, w.lower(), " " + w.lower()) if w}
        return sorted({self.tokenizer(form, add_special_tokens=False).input_ids[0] for form in forms})

    def token_text(self, token_id: int) -> str:
        """The text of one token."""
        return self.tokenizer.decode([token_id])

    def _groups(self, prompt_ids: list[list[int]]) -> list[list[int]]:
        """Rows decoded as one batch, at most `max_batch_rows` each: one prompt's rows (an instruction's samples),
        so that they come out as they would alone; any rows together when the transformers decoder may share."""
        ordered = [list(range(len(prompt_ids)))] if self.share_batches else list(_rows_by_prompt(prompt_ids).values())
        step = self.max_batch_rows
        return [rows[i : i + step] for rows in ordered for i in range(0, len(rows), step)]

    def _run(self, jobs: list[Decoding], rows: list[int]) -> list[list[Generation]]:
        """Drive the batches' decoding loops side by side, admitting one when its rows fit within `max_batch_rows`
        beside those running. Each loop asks for its forwards; they go in together where the decoder merges
        them (a batch's results never depend on its neighbours), else one after another."""
        results: list[list[Generation]] = [[] for _ in jobs]
        waiting = deque(range(len(jobs)))
        asked: dict[int, ForwardRequest] = {}

        def advance(j: int, out: object) -> None:
            try:
                asked[j] = jobs[j].send(out)
            except StopIteration as stop:
                asked.pop(j, None)
                results[j] = stop.value

        while waiting or asked:
            running = sum(len(r["input_ids"]) for r in asked.values())
            while waiting and (not asked or running + rows[waiting[0]] <= self.max_batch_rows):
                running += rows[waiting[0]]
                advance(waiting.popleft(), None)
            if self._before_step is not None:
                self._before_step()
            if self._merge_forwards:
                outs = self.sampler.forward_many(list(asked.values()))
            else:
                outs = [self.sampler(**request) for request in asked.values()]
            for j, out in zip(list(asked), outs, strict=True):
                advance(j, out)
        return results

    def _prefix_cache(self, prefix: tuple[int, ...]) -> DynamicCache:
        """KV cache of the prompts' common head, computed once per head (each method's prompt has its own) and
        copied per use."""
        cache = self._prefixes.pop(prefix, None)
        if cache is None:
            cache = self.sampler(input_ids=self._tensor([prefix]), use_cache=True, logits_to_keep=1).cache
            if len(self._prefixes) >= PROMPT_HEADS_KEPT:
                del self._prefixes[next(iter(self._prefixes))]
        self._prefixes[prefix] = cache
        return copy.deepcopy(cache)

    def _generate_rows(
        self,
        prompt_ids: list[list[int]],
        head_ids: list[int],
        seeds: Sequence[int],
        max_new_tokens: int,
        sampling: Sampling,
        guide: Callable[[int, str, int], bool | str],
        on_finish: Callable[[int, str], set[int]],
        biased: list[list[int]],
        keep_states: bool = False,
    ) -> Decoding:
        """One batch's decoding loop: it yields each forward it needs (the arguments) and is sent the output."""
        batch = yield from self._prefill(prompt_ids, head_ids)
        rows = _Rows(self.tokenizer, self._eos_ids, seeds, max_new_tokens, guide, on_finish, biased, keep_states)
        while rows.active:
            feed, keep = rows.step(batch.logits, sampling)
            if not keep:
                break
            if len(keep) < len(rows.active):
                batch.select(self._tensor(keep))
                rows.active = [rows.active[i] for i in keep]
            states = yield from self._decode_step(batch, [feed[r] for r in rows.active])
            if keep_states:
                rows.record_states(states)
        return rows.generations()

    def _prefill(self, prompt_ids: list[list[int]], head_ids: list[int]) -> Generator[ForwardRequest, object, "_Batch"]:
        """The prompts' forward after their common head (from its kept KV cache), one row per distinct prompt, then
        spread to the batch's rows: rows asking for the same prompt (the n demos of one instruction) share it."""
        # The head is computed once per process. The split depends on the head and the prompt only (never on
        # earlier requests), so a prompt is always computed the same way. Every row keeps a token to prefill.
        prefix_len = _common_prefix_len([*prompt_ids, head_ids], limit=min(len(p) for p in prompt_ids) - 1)
        prefix = tuple(prompt_ids[0][:prefix_len])
        suffixes = [p[prefix_len:] for p in prompt_ids]

        distinct: dict[tuple[int, ...], int] = {}
        row_to_distinct = [distinct.setdefault(tuple(s), len(distinct)) for s in suffixes]
        uniq = list(distinct)
        width = max(len(s) for s in uniq)
        # Pad between the prefix and each suffix, so that every row's last token is its real last token.
        input_ids = self._tensor([[self._pad_id] * (width - len(s)) + list(s) for s in uniq])
        suffix_mask = self._tensor([[0] * (width - len(s)) + [1] * len(s) for s in uniq])
        position_ids = (prefix_len + suffix_mask.cumsum(1) - 1).clamp(min=prefix_len)
        attention_mask = torch.cat([suffix_mask.new_ones(len(uniq), prefix_len), suffix_mask], 1)

        cache = None
        if prefix_len:
            cache = self._prefix_cache(prefix)
            cache.batch_repeat_interleave(len(uniq))
        out = yield _request(input_ids, attention_mask, position_ids, cache)
        index = self._tensor(row_to_distinct)
        cache = out.cache
        cache.batch_select_indices(index)
        return _Batch(cache, out.logits[index, -1], attention_mask[index], position_ids[index, -1])

    def _decode_step(
        self, batch: "_Batch", feed_rows: list[list[int]]
    ) -> Generator[ForwardRequest, object, torch.Tensor | None]:
        """One decode step's forward: each row's tokens to feed (its next, and any written text with it). Returns
        the final-layer state at each row's last fed token, where the decoder gives it."""
        # Left-padded, so that every row's last position is its real last token.
        width = max(len(f) for f in feed_rows)
        step_mask = self._tensor([[0] * (width - len(f)) + [1] * len(f) for f in feed_rows])
        step_positions = batch.positions.unsqueeze(1) + step_mask.cumsum(1)
        batch.attention_mask = torch.cat([batch.attention_mask, step_mask], 1)
        step_ids = self._tensor([[self._pad_id] * (width - len(f)) + f for f in feed_rows])
        out = yield _request(step_ids, batch.attention_mask, step_positions, batch.cache)
        batch.positions = step_positions[:, -1]
        batch.cache = out.cache
        batch.logits = out.logits[:, -1]
        return getattr(out, "states", None)

    # --- extraction -----------------------------------------------------------------------------------------

    def token_ends(self, text: str) -> list[int]:
        return [
            end for start, end in self.tokenizer(text, return_offsets_mapping=True)["offset_mapping"] if end > start
        ]

    @torch.inference_mode()
    def hidden_states_at(self, text: str, char_ends: Sequence[int], layer: int = -1) -> np.ndarray:
        if not -1 <= layer <= self.num_layers:
            raise ValueError(f"layer {layer} is outside 0..{self.num_layers} (or -1, the final layer)")
        enc = self.tokenizer(text, return_offsets_mapping=True)
        offsets = enc["offset_mapping"]
        positions = [_token_ending_at(offsets, end, text) for end in char_ends]
        # The backbone alone, no LM head. Its last state is the final layer's after the final norm; an inner
        # layer's states are the residual stream after that block.
        final = layer in (-1, self.num_layers)
        out = self.model.base_model(input_ids=self._tensor([enc["input_ids"]]), output_hidden_states=not final)
        hidden = out.last_hidden_state[0] if final else out.hidden_states[layer][0]
        return hidden[positions].float().cpu().numpy()


@dataclass
class _Batch:
    """What the forwards carry for one batch's rows still decoding, in batch order."""

    cache: object  # the KV cache (a DynamicCache, or the decoder's own)
    logits: torch.Tensor  # [rows, vocab]: at each row's last position
    attention_mask: torch.Tensor  # [rows, positions so far]
    positions: torch.Tensor  # [rows]: each row's last position

    def select(self, index: torch.Tensor) -> None:
        """Keep the rows at `index` (batch positions), in that order."""
        self.cache.batch_select_indices(index)
        self.attention_mask = self.attention_mask[index]
        self.positions = self.positions[index]


class _Rows:
    """One batch's rows as they decode, each by its row id in the batch: its tokens and text (and where each token
    ends in it), its own seeded random stream, the text the guide wrote that is still to feed, the tokens its copy
    bias raises, the final-layer states kept of its fed tokens, and whether it ended or was abandoned."""

    def __init__(
        self,
        tokenizer,
        eos_ids: frozenset[int],
        seeds: Sequence[int],
        max_new_tokens: int,
        guide: Callable[[int, str, int], bool | str],
        on_finish: Callable[[int, str], set[int]],
        biased: list[list[int]],
        keep_states: bool = False,
    ) -> None:
        self._tokenizer, self._eos_ids, self._max_new_tokens = tokenizer, eos_ids, max_new_tokens
        self._keep_states = keep_states
        self._biased = biased
        self._guide, self._on_finish = guide, on_finish
        rows = len(seeds)
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self.tokens: list[list[int]] = [[] for _ in range(rows)]
        self.forced: list[deque[int]] = [deque() for _ in range(rows)]  # written tokens still to feed, one a step
        self.sampled = [0] * rows  # tokens sampled since the guide last wrote text (the current state's length)
        self.texts = [""] * rows
        self.ends: list[list[int]] = [[] for _ in range(rows)]  # where each token ends in its row's text
        self.states: list[dict[int, torch.Tensor]] = [{} for _ in range(rows)]  # token index -> final-layer state
        self.abandoned: set[int] = set()
        self.ended: set[int] = set()  # rows that sampled an end of sequence (a decoded token, not in the text)
        self.active = list(range(rows))  # row ids still generating, in batch order

    def step(self, logits: torch.Tensor, sampling: Sampling) -> tuple[dict[int, list[int]], list[int]]:
        """Every active row takes its next token, written or sampled from its row of `logits`. Returns the tokens
        to feed per row id, and the batch positions of the rows that go on (the others finished or were
        abandoned; `on_finish` heard of each that finished)."""
        # A few rows: decoding is memory-bound, so text the guide writes goes in at once, with the row's next
        # token. Many rows: a wide step would cost as many forwards as it saves; one token a step.
        write_at_once = len(self.active) <= WIDE_WRITE_ROWS
        feed: dict[int, list[int]] = {}
        # Sampled on the CPU, where the per-row generators live, whatever device runs the model.
        generated, biased = [self.tokens[r] for r in self.active], [self._biased[r] for r in self.active]
        probs = next_token_probs(logits.float().cpu(), generated, sampling, biased)
        drawn = draw_tokens(probs, [None if self.forced[r] else self.generators[r] for r in self.active])
        keep = []
        for i, r in enumerate(self.active):
            if self._take(r, drawn[i], feed, write_at_once):
                keep.append(i)
            else:
                self.abandoned |= self._on_finish(r, self.texts[r])
        return feed, [i for i in keep if self.active[i] not in self.abandoned]

    def _take(self, r: int, drawn: int, feed: dict[int, list[int]], write_at_once: bool) -> bool:
        """Row r takes its next token: the next written one, else `drawn`. Whether the row goes on."""
        was_written = bool(self.forced[r])
        tok = self.forced[r].popleft() if was_written else drawn
        if tok in self._eos_ids:
            self.ended.add(r)
            return False
        self.tokens[r].append(tok)
        feed[r] = [tok]
        self.sampled[r] += not was_written
        self.texts[r] = self._decoded(r)
        self.ends[r].append(len(self.texts[r]))
        decision = False if self.forced[r] else self._ask_guide(r, feed, write_at_once)
        return decision is not True and len(self.tokens[r]) < self._max_new_tokens

    def _ask_guide(self, r: int, feed: dict[int, list[int]], write_at_once: bool) -> bool | str:
        """The guide's say on row r's text (True: it is done). Text the guide writes is fed with this step's token
        and the guide asked again (`write_at_once`), or else fed a token a step from the next step on."""
        decision = self._guide(r, self.texts[r], self.sampled[r])
        while isinstance(decision, str) and decision:
            ids = self._tokenizer(decision, add_special_tokens=False).input_ids
            self.sampled[r] = 0
            if not write_at_once:
                self.forced[r].extend(ids)
                break
            self.tokens[r] += ids
            feed[r] += ids
            self.texts[r] = self._decoded(r)
            self.ends[r] += [len(self.texts[r])] * len(ids)  # written text: only its last token's state is kept
            decision = self._guide(r, self.texts[r], 0)  # then the guide asks again, as after any write
        return decision

    def _decoded(self, r: int) -> str:
        return self._tokenizer.decode(self.tokens[r], skip_special_tokens=True)

    def record_states(self, states: torch.Tensor) -> None:
        """A decode step's final-layer states, one per active row: the state of the row's last fed token."""
        for r, state in zip(self.active, states.float().cpu(), strict=True):
            self.states[r][len(self.tokens[r]) - 1] = state

    def generations(self) -> list[Generation]:
        return [
            Generation(text, len(self.tokens[r]) + (r in self.ended), r not in self.abandoned, *self._kept_states(r))
            for r, text in enumerate(self.texts)
        ]

    def _kept_states(self, r: int) -> tuple[np.ndarray | None, tuple[int, ...], tuple[int, ...]]:
        if not self._keep_states:
            return None, (), ()
        kept = self.states[r]
        width = next(iter(kept.values())).shape[0] if kept else 0
        states = np.full((len(self.tokens[r]), width), np.nan, dtype=np.float32)
        for index, state in kept.items():
            states[index] = state.numpy()
        return states, tuple(self.tokens[r]), tuple(self.ends[r])


def next_token_probs(
    logits: torch.Tensor, generated: Sequence[list[int]], sampling: Sampling, biased: Sequence[list[int]] = ()
) -> torch.Tensor:
    """Rows of `logits` (float32) turned into the distributions to sample from; row i has generated
    `generated[i]` so far (for the repetition penalty), and its copy bias raises `biased[i]` (none past its end)."""
    logits = logits.clone()
    if sampling.copy_bias:
        for row, ids in enumerate(biased):
            if ids:
                logits[row, ids] += sampling.copy_bias
    if sampling.repetition_penalty != 1.0:
        for row, seen in enumerate(generated):
            if seen:
                index = torch.tensor(sorted(set(seen)))
                chosen = logits[row, index]
                penalised = torch.where(
                    chosen > 0, chosen / sampling.repetition_penalty, chosen * sampling.repetition_penalty
                )
                logits[row, index] = penalised
    logits /= sampling.temperature
    if 0 < sampling.top_k < logits.shape[-1]:
        kth = torch.topk(logits, sampling.top_k, dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, -torch.inf)
    probs = torch.softmax(logits, dim=-1)
    if sampling.top_p >= 1.0 and sampling.min_p <= 0.0:
        return probs
    if sampling.top_p < 1.0:
        probs = nucleus(probs, sampling.top_p)
    if sampling.min_p > 0.0:
        probs = probs.masked_fill(probs < sampling.min_p * probs.max(dim=-1, keepdim=True).values, 0.0)
    return probs / probs.sum(dim=-1, keepdim=True)


def nucleus(probs: torch.Tensor, top_p: float, candidates: int = NUCLEUS_CANDIDATES) -> torch.Tensor:
    """`probs` with all but each row's nucleus zeroed: the smallest set of likeliest tokens whose mass reaches
    `top_p` (a token goes when the mass before it already does). Only the likeliest `candidates` are sorted: a
    full sort of the vocabulary for every row at every step costs a large share of an encode
    (`bench/encoder_profile.md`); a row whose nucleus may reach past them is sorted in full."""
    full = candidates >= probs.shape[-1]
    if full:
        top, order = torch.sort(probs, dim=-1, descending=True)
    else:
        top, order = torch.topk(probs, candidates, dim=-1)  # sorted, likeliest first
    drop = (top.cumsum(-1) - top) >= top_p
    kept = torch.zeros_like(probs).scatter(-1, order, top.masked_fill(drop, 0.0))
    wide = (~drop[:, -1]).nonzero().squeeze(1)  # the last candidate is still in: the nucleus may be wider
    if not full and len(wide):
        kept[wide] = nucleus(probs[wide], top_p, probs.shape[-1])
    return kept


def draw_tokens(probs: torch.Tensor, generators: Sequence[torch.Generator | None]) -> list[int]:
    """One token per row of `probs`, by inverse CDF from one uniform of the row's own generator (rows whose
    generator is None draw nothing and get -1). One batched search for all rows, rather than a torch.multinomial
    call per row, whose cost over a whole vocabulary adds up over rows and steps."""
    rows = [i for i, g in enumerate(generators) if g is not None]
    out = [-1] * len(generators)
    if rows:
        cdf = probs[rows].cumsum(-1)
        uniform = torch.cat([torch.rand(1, generator=generators[i], dtype=torch.float64) for i in rows])
        # right=True: the first token whose cumulative mass exceeds the draw, which has mass of its own.
        picked = torch.searchsorted(cdf, (uniform.unsqueeze(1) * cdf[:, -1:].double()).float(), right=True)
        for i, token in zip(rows, picked.clamp(max=probs.shape[-1] - 1).squeeze(1).tolist(), strict=True):
            out[i] = token
    return out


def _token_ending_at(offsets: Sequence[tuple[int, int]], char_end: int, text: str) -> int:
    for index, (start, end) in enumerate(offsets):
        if end == char_end and end > start:
            return index
        if start < char_end < end:
            raise TokenBoundaryError(f"offset {char_end} falls inside token {text[start:end]!r} (chars {start}..{end})")
    raise TokenBoundaryError(f"no token ends at offset {char_end}")


def _request(
    input_ids: torch.Tensor, attention_mask: torch.Tensor, position_ids: torch.Tensor, cache: object
) -> ForwardRequest:
    return {
        "input_ids": input_ids,
        "attention_mask": attention_mask,
        "position_ids": position_ids,
        "cache": cache,
        "use_cache": True,
        "logits_to_keep": 1,
    }


def _rows_by_prompt(prompt_ids: list[list[int]]) -> dict[tuple[int, ...], list[int]]:
    groups: dict[tuple[int, ...], list[int]] = {}
    for row, ids in enumerate(prompt_ids):
        groups.setdefault(tuple(ids), []).append(row)
    return groups


def _common_prefix_len(sequences: list[list[int]], limit: int) -> int:
    first = sequences[0]
    length = 0
    limit = min(limit, *(len(seq) for seq in sequences))
    while length < limit and all(seq[length] == first[length] for seq in sequences):
        length += 1
    return length


def _sampler(
    loaded: LoadedModel, dtype: torch.dtype, decoder: Decoder, max_rows: int, max_new_tokens: int
) -> tuple["PreTrainedModel | llama_decoder.LlamaDecoder | LlamaCppDecoder", str, str]:
    """The forward that samples, sampling in `dtype`: (it, the decoder's name, what it decodes by: its part of the
    demos' cache key)."""
    model = loaded.model
    # `auto` takes the llama decoder on a CPU, or where a sampling copy is made anyway (another dtype): with one
    # dtype for both roles on a GPU its fused matrices would cost memory the transformers forward does not.
    copied = dtype != model.dtype or model.device.type == "cpu"
    lean = copied and llama_decoder.supports(model)
    precision = str(dtype).removeprefix("torch.")
    if decoder == "llamacpp":
        # its KV streams are sized for the longest completion asked for
        sampler = _llamacpp_decoder(loaded, max_rows, max_new_tokens)
        return sampler, "llamacpp", sampler.version  # the GGUF's own formats, whatever dtype
    if decoder == "llama" or (decoder == "auto" and lean):
        return llama_decoder.LlamaDecoder(model, dtype), "llama", f"{precision}-{llama_decoder.VERSION}"
    sampler = model if dtype == model.dtype else copy.deepcopy(model).to(dtype).eval()  # a copy in another dtype
    return sampler, "transformers", precision


def _llamacpp_decoder(loaded: LoadedModel, max_rows: int, max_new_tokens: int) -> "LlamaCppDecoder":
    if loaded.gguf is None:
        raise ModelSourceError(
            f"INCLET_ENCODER_DECODER=llamacpp reads the model's GGUF file, and {loaded.name} did not come from one "
            "(use a packaged alias or a .gguf path)"
        )
    try:
        from inclet.encoder.backends.llamacpp_decoder import LlamaCppDecoder
    except ImportError as exc:
        raise ModelSourceError(
            f"INCLET_ENCODER_DECODER=llamacpp needs llama-cpp-python (pip install 'inclet-encoder[llamacpp]'): {exc}"
        ) from exc
    vocab_size = int(loaded.model.config.get_text_config().vocab_size)
    return LlamaCppDecoder(loaded.gguf, vocab_size=vocab_size, max_rows=max_rows, max_new_tokens=max_new_tokens)


def _eos_ids(model: PreTrainedModel, tokenizer) -> frozenset[int]:
    ids = {tokenizer.eos_token_id}
    configured = getattr(model.generation_config, "eos_token_id", None)
    ids.update(configured if isinstance(configured, list) else [configured])
    return frozenset(i for i in ids if i is not None)
