"""The `chunkrl` command: the process's OpenMP wait policy, then `cli.main`.

OpenMP reads `OMP_WAIT_POLICY` once, when torch loads it, so it is set here, before anything
imports torch. PASSIVE: a torch thread with nothing to do sleeps instead of spinning, so an
update on two threads does not fight another process for the cores (two runs side by side,
env workers). Measured on 2 cores (`benchmarks/omp_wait_policy.py`, BENCHMARKS.md § Two runs
on the same cores): 200 BC updates beside two busy processes 6.9-11.4 s spinning, 4.7-5.7 s
sleeping; on idle cores sleeping is 3-6 % slower. An OMP_WAIT_POLICY already set is kept.
"""

import os


def main() -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from chunkrl.cli import main as cli_main

    return cli_main()
