"""``python -m sb3_conther <command> ...``: RL Zoo with sb3_conther registered, from any folder (as ``zoo_plugin.py``).

Only :func:`sb3_conther.zoo.main` runs here, so that what is pickled names the classes in ``sb3_conther.zoo``.
"""

from sb3_conther.zoo import main

if __name__ == "__main__":
    main()
