#!/usr/bin/env python
"""Train a SOGM network: a thin entry point over `sogm train` (same options), handy under torchrun:

    python scripts/train.py LOG --preset small --out runs/small
    torchrun --nproc_per_node 2 scripts/train.py LOG --preset paper --out runs/paper
    (the same as: torchrun --nproc_per_node 2 -m sogm.cli train LOG --preset paper --out runs/paper)
"""

import sys

from sogm.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
