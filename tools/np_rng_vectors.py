#!/usr/bin/env python3
"""Test vectors of numpy's random generator for the engine's port (`minigrid::rng`).

MiniGrid draws every layout through `np.random.Generator(PCG64(SeedSequence(seed)))`
and `Generator.integers(lo, hi)`; the Rust engine reproduces that chain bit for bit.
These vectors pin it down apart from any env generator, so an RNG bug shows up here
and not as a wrong layout (`minigrid/tests/golden.rs::numpy_rng_vectors` reads them).

Output on stdout, one vector per line, per seed in two blocks:

    S <seed>            first time: a fresh Generator; the I lines draw from it in order
    I <lo> <hi> <out>   out = Generator.integers(lo, hi)
    S <seed>            second time: a fresh bare PCG64 bit generator
    R <out>             out = the next raw 64-bit output

The spans cover what the engine draws (small ranges, a span of 1 that consumes no
randomness) and the edges of numpy's bounded-integer code: Lemire rejection near 2^32,
powers of two, and the 2^32 span that takes one whole 32-bit draw.

    $BIMRL_REF_VENV/bin/python tools/np_rng_vectors.py | gzip -9n > vectors.txt.gz
"""
import random
import sys

import numpy as np

SEEDS = list(range(51)) + [2**32 - 1, 2**32, 2**63 - 1, 2**64, 2**100 + 7]
DRAWS_PER_SEED = 500
RAW_PER_SEED = 8
EDGE_SPANS = [1, 1, 2, 3, 4, 5, 7, 8, 9, 12, 16, 17, 100, 1000, 2**16 + 1, 2**31,
              2**31 + 1, 3 * 2**30, 2**32 - 1, 2**32]


def main() -> int:
    choose = random.Random(20261215)
    out = sys.stdout
    for seed in SEEDS:
        gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
        out.write(f"S {seed}\n")
        for _ in range(DRAWS_PER_SEED):
            lo = choose.randint(-10, 30)
            # Mostly the edge spans; a quarter anywhere up to 2^32.
            span = choose.choice(EDGE_SPANS) if choose.random() < 0.75 else choose.randint(1, 2**32)
            out.write(f"I {lo} {lo + span} {int(gen.integers(lo, lo + span))}\n")
        out.write(f"S {seed}\n")
        raw = np.random.PCG64(np.random.SeedSequence(seed))
        for value in raw.random_raw(RAW_PER_SEED):
            out.write(f"R {int(value)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
