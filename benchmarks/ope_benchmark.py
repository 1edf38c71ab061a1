"""OPE accuracy on real policies: PCM vs PAM vs FQE on held-out target policies.

The runner is package code (:mod:`torchrl_pcm.benchmark`); this script is the same as
``torchrl-pcm benchmark ARGS`` (see ``torchrl-pcm benchmark --help``), e.g.::

    python benchmarks/ope_benchmark.py --preset hopper-builtin --out runs/ope-hopper-ars
"""

import sys

from torchrl_pcm.cli import main

if __name__ == "__main__":
    sys.exit(main(["benchmark", *sys.argv[1:]]))
