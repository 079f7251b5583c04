"""The files shipped inside the package, as rl_zoo3 ships its own hyperparameters (in a checkout, links to the
top-level folders of the same names; in an installed wheel, copies)."""

from pathlib import Path

#: The variants' YAML files: rl_zoo3 ``-conf`` files, one per variant, each with its tasks.
HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"
#: The study files (``python -m sb3_conther.study run <name>``).
STUDIES = Path(__file__).resolve().parent / "studies"
