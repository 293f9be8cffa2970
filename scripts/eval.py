#!/usr/bin/env python
"""Evaluate a trained run against the baselines: the same as `sogm eval` (see sogm/evaluate.py)."""

import sys

from sogm.evaluation.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
