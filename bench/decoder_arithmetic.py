"""The sampling decoder's matrix products in float32, bfloat16 and int8 (torch's dynamic quantisation), on this
host: time per decode step's products at a few batch widths, and whether each gives a row the same bits in a batch
as alone (what lets the encoder decode instructions side by side without changing their vectors).

    python bench/decoder_arithmetic.py [--rows 1,4,12,32,64] [--repeats 20]

The weights are SmolLM2-135M's shapes (30 blocks of q/k/v, o, gate/up and down products, and the LM head), random;
the product's cost does not depend on the values.
"""

import argparse
import time

import torch
import torch.nn.functional as F

from inclet.encoder.backends.registry import cpu_flags

SHAPES = [(960, 576), (576, 576), (3072, 576), (576, 1536)]  # per block: q/k/v, o, gate/up, down (out, in)
BLOCKS = 30
HEAD = (49152, 576)


def products(dtype: str) -> tuple[list, callable]:
    """One block's weights and the LM head in `dtype`, and the product `rows @ weight.T` for them."""
    generator = torch.Generator().manual_seed(0)
    weights = [torch.randn(*shape, generator=generator) * 0.02 for shape in [*SHAPES, HEAD]]
    if dtype == "int8":
        packed = []
        for w in weights:
            q = torch.quantize_per_channel(w, w.abs().amax(1) / 127, torch.zeros(len(w), dtype=torch.long), 0,
                                           torch.qint8)  # fmt: skip
            packed.append(torch.ops.quantized.linear_prepack(q, None))
        return packed, lambda x, w: torch.ops.quantized.linear_dynamic(x, w)
    cast = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
    return [w.to(cast) for w in weights], lambda x, w: F.linear(x.to(cast), w)


def step_ms(weights: list, product, rows: int, repeats: int) -> float:
    inputs = {shape[1]: torch.randn(rows, shape[1]) for shape in [*SHAPES, HEAD]}

    def one_step() -> None:
        for _ in range(BLOCKS):
            for w, (_, width) in zip(weights[:-1], SHAPES, strict=True):
                product(inputs[width], w)
        product(inputs[HEAD[1]], weights[-1])

    one_step()
    start = time.perf_counter()
    for _ in range(repeats):
        one_step()
    return 1e3 * (time.perf_counter() - start) / repeats


def rows_independent(weights: list, product) -> bool:
    """Whether the first rows of a batch of 12 get the bits they get alone (each padded to a block of 4 copies, as
    the decoder pads a short product), for every weight."""
    generator = torch.Generator().manual_seed(1)
    for w, width in zip(weights, [s[1] for s in [*SHAPES, HEAD]], strict=True):
        rows = 3 * torch.randn(12, width, generator=generator)
        alone = torch.cat([product(rows[i : i + 1].repeat(4, 1), w)[:1] for i in range(4)])
        if not torch.equal(product(rows, w)[:4], alone):
            return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="1,4,12,32,64", help="batch widths (rows per product)")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    widths = [int(r) for r in args.rows.split(",")]
    flags = sorted(f for f in cpu_flags() if f.startswith(("avx512_bf16", "amx", "avx512_vnni", "avx_vnni")))
    print(f"{torch.get_num_threads()} threads; CPU flags: {' '.join(flags) or 'none of avx512_bf16/amx/vnni'}")
    print("| products | " + " | ".join(f"{w} rows (ms a step)" for w in widths) + " | a row's bits as alone |")
    print("|---|" + "---|" * (len(widths) + 1))
    for dtype in ("float32", "bfloat16", "int8"):
        weights, product = products(dtype)
        times = [step_ms(weights, product, w, args.repeats) for w in widths]
        same = rows_independent(weights, product)
        print(f"| {dtype} | " + " | ".join(f"{t:.1f}" for t in times) + f" | {'yes' if same else 'no'} |", flush=True)


if __name__ == "__main__":
    main()
