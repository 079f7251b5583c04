"""``python -m sb3_conther.compare``: the command line of :mod:`sb3_conther.experiments.compare`, which it is when imported."""

import sys

from sb3_conther.experiments import compare

if __name__ == "__main__":
    compare.main()
else:
    sys.modules[__name__] = compare
