"""``python -m sb3_conther.zoo <command> ...``: the same as ``python -m sb3_conther``."""

from sb3_conther.zoo import main

main()
