"""The InCLET encoder: instructions to task vectors."""

import os

# MKL's strict reproducible mode, read at its first product (so before any model runs): a GEMM's bits then depend
# neither on its thread count nor, from 4 rows up, on the other rows of its block. Replicas of any size and
# adaptive threads give the same vectors, and the float32 decoder may share products between instructions.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")
