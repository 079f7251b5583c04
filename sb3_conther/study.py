"""``python -m sb3_conther.study``: the command line of the studies, :mod:`sb3_conther.experiments.study`.

Imported, this name is that module itself (``from sb3_conther import study``).
"""

import sys

from sb3_conther.experiments import study

if __name__ == "__main__":
    study.main()
else:
    sys.modules[__name__] = study
