"""``python -m sb3_conther.study``: the command line of :mod:`sb3_conther.experiments.study`, which it is when imported."""

import sys

from sb3_conther.experiments import study

if __name__ == "__main__":
    study.main()
else:
    sys.modules[__name__] = study
