"""``python -m sb3_conther <command> ...``: RL Zoo with sb3_conther registered, from any folder (as ``zoo_plugin.py``).

This module only hands over to :func:`sb3_conther.zoo.main`: the classes stay in ``sb3_conther.zoo``,
which is imported, not run as ``__main__``, so that anything pickled refers to them by name.
"""

from sb3_conther.zoo import main

if __name__ == "__main__":
    main()
