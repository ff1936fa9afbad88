"""The sampling forward on llama.cpp (llama-cpp-python's C API) over the model's own GGUF file.

It stands in for the transformers forward in `TransformersLM`'s sampling loop (`INCLET_ENCODER_DECODER=llamacpp`): the
same requests (left-padded ids, mask, positions, a cache) give the last position's logits, so the guided format, the
per-row seeds and the parse rules stay the loop's own. The weights stay quantised (a few bits a weight, so a step reads
a fraction of the bytes a bfloat16 copy reads), so one row decodes faster than on the llama decoder, but the
cost grows with every row (no batched kernel for these formats): it suits narrow batches
(`bench/encoder_latency.md`). Each row is a llama.cpp sequence with a KV stream of its own, so a row's attention
never sees another row's cells: a row's results depend on its own batch only, as with the other decoders.
"""

from dataclasses import dataclass
from pathlib import Path

import llama_cpp as lc
import numpy as np
import torch

VERSION = f"llamacpp-{lc.__version__}"
# KV cells a sequence has beyond its new tokens: room for the prompt (a SmolLM2 demo prompt is ~150 tokens).
PROMPT_CELLS = 384
# Tokens per llama_decode call; longer inputs go in several calls.
BATCH_TOKENS = 512


class LlamaCppError(RuntimeError):
    """llama.cpp refused a model, a context or a forward."""


@dataclass
class DecoderOutput:
    logits: torch.Tensor  # [rows, 1, vocab], float32: the last real position's
    cache: "SequenceCache"


class _Sequences:
    """The context's sequence ids, each a KV stream: handed out, copied and cleared."""

    def __init__(self, memory: object, count: int) -> None:
        self._memory = memory
        self._free = list(range(count - 1, -1, -1))
        self.closed = False

    def take(self) -> int:
        if not self._free:
            raise LlamaCppError("llama.cpp ran out of sequences: more rows at once than INCLET_ENCODER_BATCH_ROWS")
        return self._free.pop()

    def copy(self, source: int) -> int:
        target = self.take()
        lc.llama_memory_seq_cp(self._memory, source, target, -1, -1)
        return target

    def release(self, seqs: list[int]) -> None:
        if self.closed:
            return
        for seq in seqs:
            lc.llama_memory_seq_rm(self._memory, seq, -1, -1)
            self._free.append(seq)


class SequenceCache:
    """A batch's KV cache: row i is sequence `seqs[i]`. Repeating, selecting and copying rows copy or drop whole
    sequences, as transformers' cache methods do for rows; a cache that is dropped frees its sequences."""

    def __init__(self, sequences: _Sequences, seqs: list[int]) -> None:
        self._sequences = sequences
        self.seqs = seqs

    def batch_repeat_interleave(self, repeats: int) -> None:
        self.seqs = [s if k == 0 else self._sequences.copy(s) for s in self.seqs for k in range(repeats)]

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        chosen: list[int] = []
        for i in indices.tolist():  # a row chosen twice is copied; rows not chosen are freed
            seq = self.seqs[i]
            chosen.append(self._sequences.copy(seq) if seq in chosen else seq)
        self._sequences.release([s for s in self.seqs if s not in chosen])
        self.seqs = chosen

    def __deepcopy__(self, memo: dict) -> "SequenceCache":
        return SequenceCache(self._sequences, [self._sequences.copy(s) for s in self.seqs])

    def __del__(self) -> None:
        self._sequences.release(self.seqs)


class LlamaCppDecoder:
    """Callable like a transformers causal LM's forward, as `TransformersLM`'s sampling loop calls it."""

    version = VERSION

    def __init__(self, gguf: Path, *, vocab_size: int, max_rows: int, max_new_tokens: int) -> None:
        lc.llama_backend_init()
        lc.llama_log_set(_quiet, None)
        self._model = lc.llama_model_load_from_file(str(gguf).encode(), lc.llama_model_default_params())
        if not self._model:
            raise LlamaCppError(f"llama.cpp could not load {gguf}")
        self.vocab_size = lc.llama_vocab_n_tokens(lc.llama_model_get_vocab(self._model))
        if self.vocab_size != vocab_size:
            raise LlamaCppError(f"{gguf.name}: llama.cpp reads {self.vocab_size} tokens, transformers {vocab_size}")
        # the loop holds a batch's rows, the shared head and its copy at once
        sequences = min(max_rows + 4, 256)
        self._cells = -(-(PROMPT_CELLS + max_new_tokens) // 256) * 256  # rounded up to 256
        params = lc.llama_context_default_params()
        params.n_ctx = self._cells * sequences
        params.n_batch = params.n_ubatch = BATCH_TOKENS
        params.n_seq_max = sequences
        params.kv_unified = False  # a stream per sequence
        params.flash_attn_type = lc.LLAMA_FLASH_ATTN_TYPE_ENABLED
        self._threads = params.n_threads = params.n_threads_batch = torch.get_num_threads()
        self._context = lc.llama_init_from_model(self._model, params)
        if not self._context:
            raise LlamaCppError(f"llama.cpp could not make a context for {gguf} with {sequences} sequences")
        self._sequences = _Sequences(lc.llama_get_memory(self._context), sequences)
        self._batch = lc.llama_batch_init(BATCH_TOKENS, 0, 1)

    def __call__(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.Tensor | None = None,
        cache: SequenceCache | None = None,
        **_: object,
    ) -> DecoderOutput:
        rows, width = input_ids.shape
        # the step's own columns: real tokens, not the left padding
        real = torch.ones_like(input_ids) if attention_mask is None else attention_mask[:, -width:]
        if position_ids is None:
            position_ids = (real.cumsum(1) - 1).clamp(min=0)
        if cache is None:
            cache = SequenceCache(self._sequences, [self._sequences.take() for _ in range(rows)])
        # the service fits torch's thread count to the free cores before each step; llama.cpp follows it
        threads = torch.get_num_threads()
        if threads != self._threads:
            lc.llama_set_n_threads(self._context, threads, threads)
            self._threads = threads
        tokens = [
            (int(token), int(position), seq, column == width - 1)
            for row, seq in enumerate(cache.seqs)
            for column, (token, position, keep) in enumerate(
                zip(input_ids[row].tolist(), position_ids[row].tolist(), real[row].tolist(), strict=True)
            )
            if keep
        ]
        logits = np.empty((rows, self.vocab_size), dtype=np.float32)
        last_rows = iter(range(rows))
        for start in range(0, len(tokens), BATCH_TOKENS):
            chunk = tokens[start : start + BATCH_TOKENS]
            self._decode(chunk)
            for index, (_, _, _, last) in enumerate(chunk):
                if last:
                    pointer = lc.llama_get_logits_ith(self._context, index)
                    logits[next(last_rows)] = np.ctypeslib.as_array(pointer, shape=(self.vocab_size,))
        return DecoderOutput(torch.from_numpy(logits).unsqueeze(1), cache)

    def _decode(self, chunk: list[tuple[int, int, int, bool]]) -> None:
        batch = self._batch
        batch.n_tokens = len(chunk)
        for i, (token, position, seq, last) in enumerate(chunk):
            batch.token[i] = token
            batch.pos[i] = position
            batch.n_seq_id[i] = 1
            batch.seq_id[i][0] = seq
            batch.logits[i] = last
        status = lc.llama_decode(self._context, batch)
        if status != 0:
            raise LlamaCppError(
                f"llama_decode failed ({status}): a row longer than {self._cells} tokens (prompt and completion) "
                "has no KV cell left"
                if status == 1
                else f"llama_decode failed ({status})"
            )

    def __del__(self) -> None:
        if getattr(self, "_context", None):
            self._sequences.closed = True  # caches that outlive the context free nothing
            lc.llama_batch_free(self._batch)
            lc.llama_free(self._context)
        if getattr(self, "_model", None):
            lc.llama_model_free(self._model)


@lc.llama_log_callback
def _quiet(level: int, text: bytes, user_data: object) -> None:
    """llama.cpp logs every tensor it loads to stderr; its errors come back as return codes, reported above."""
