"""``python -m sb3_conther.compare``: the command line of side-by-side comparisons, :mod:`sb3_conther.experiments.compare`.

Imported, this name is that module itself (``from sb3_conther import compare``).
"""

import sys

from sb3_conther.experiments import compare

if __name__ == "__main__":
    compare.main()
else:
    sys.modules[__name__] = compare
