"""Kendall tau reference cases from SciPy for the cache-server's tests.

Writes JSON: {"scipy": version, "cases": [{"a": [...], "b": [...], "tau_b": float}]}. Half the
cases are tie-free (two permutations of 0..K-1: discordant pairs = (1 - tau) K (K-1) / 4), half
have many ties (small integers, SciPy's tau-b).

usage: python scripts/kendall_fixtures.py OUT.json
"""

import json
import sys

import numpy as np
import scipy
from scipy.stats import kendalltau


def main() -> None:
    rng = np.random.default_rng(20261213)
    cases = []
    for k in [2, 3, 5, 8, 13, 16, 31, 48, 49, 64, 100, 256]:
        for ties in (False, True):
            for _ in range(3):
                if ties:
                    a = rng.integers(0, 5, size=k)
                    b = rng.integers(0, 5, size=k)
                    if len(set(a)) == 1 or len(set(b)) == 1:
                        continue  # tau-b undefined when a ranking is all ties
                else:
                    a = rng.permutation(k)
                    b = rng.permutation(k)
                tau = kendalltau(a, b).statistic
                cases.append({"a": a.tolist(), "b": b.tolist(), "ties": ties, "tau_b": float(tau)})
    with open(sys.argv[1], "w") as f:
        json.dump({"scipy": scipy.__version__, "cases": cases}, f, separators=(",", ":"))
        f.write("\n")


if __name__ == "__main__":
    main()
