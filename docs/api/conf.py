"""Sphinx configuration of sb3_conther's API reference (``make docs``; tests/test_docs.py builds it with -W)."""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from pathlib import Path
from typing import Any

# The checkout's sb3_conther, not an installed copy: the repository root is two folders up from this file.
# conther_envs (the envs/ folder, mapped by setup.cfg's package_dir) imports only once the package is
# installed, as `make setup` does (pip install -e).
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import sb3_conther

project = "sb3-conther"
author = "sb3-conther contributors"
# The footer's "© Copyright ...": the year the project began, and who wrote it.
project_copyright = f"2026, {author}"
release = sb3_conther.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
]

# Each class's own methods only: the members it inherits from Stable-Baselines3, PyTorch and Gymnasium
# are documented there (autodoc's default). Every automodule says :members: itself: a "members" entry
# here would override the list given to `automodule:: conther_envs`.
autodoc_default_options = {
    "member-order": "bysource",
    "show-inheritance": True,
}
# Signatures stay short; the types go next to each :param: in the description.
autodoc_typehints = "description"
add_module_names = False

templates_path: list[str] = []
exclude_patterns = ["_build"]

# "--env" stays two hyphens, as typed on a command line (smartquotes would print an en dash).
smartquotes = False

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-conther {release}"


# conther_envs' task classes carry Gymnasium-style environment cards: Markdown ``## Section`` headings and
# ``| a | b |`` tables (their other markup is reST). Sphinx would read the headings as text and the
# tables as reST line blocks and substitutions; these become rubrics and grid tables here, with the
# docstrings left as Gymnasium writes them.
_MARKDOWN_HEADING = re.compile(r"(\s*)## (.+)")
_MARKDOWN_TABLE_ROW = re.compile(r"\s*\|.*\|\s*")
_MARKDOWN_TABLE_RULE = re.compile(r"\s*\|[-:| ]+\|\s*")


def _grid_table(rows: list[str]) -> list[str]:
    """A Markdown table (header, ``|---|`` rule, rows; columns aligned) as a reST grid table."""
    indent = rows[0][: len(rows[0]) - len(rows[0].lstrip())]
    rule = rows[1].strip().replace(":", "-")
    border = indent + rule.replace("|", "+")
    out = [border, rows[0], indent + rule.replace("|", "+").replace("-", "=")]
    for row in rows[2:]:
        # A cell of just "-" would start a bullet list in reST: escape it, keeping the column's width.
        cells = [f" \\{cell.strip()}".ljust(len(cell)) if cell.strip() in {"-", "*", "+"} else cell for cell in row.split("|")]
        out += ["|".join(cells), border]
    return ["", *out, ""]


def _markdown_cards(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    if not any(_MARKDOWN_HEADING.fullmatch(line) for line in lines):
        return
    out: list[str] = []
    i = 0
    while i < len(lines):
        heading = _MARKDOWN_HEADING.fullmatch(lines[i])
        if heading:
            out += [f"{heading[1]}.. rubric:: {heading[2]}", ""]
            i += 1
        elif i + 1 < len(lines) and _MARKDOWN_TABLE_ROW.fullmatch(lines[i]) and _MARKDOWN_TABLE_RULE.fullmatch(lines[i + 1]):
            end = i + 2
            while end < len(lines) and _MARKDOWN_TABLE_ROW.fullmatch(lines[end]):
                end += 1
            out += _grid_table(lines[i:end])
            i = end
        else:
            out.append(lines[i])
            i += 1
    lines[:] = out


def _command_examples(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """The indented ``python -m ...`` lines of a module docstring (also its argparse description) as a code block."""
    if what != "module":
        return
    # An indented block right after a blank line and an unindented paragraph that does not end in "::".
    starts = [
        i
        for i in range(2, len(lines))
        if re.match(r"\s+python -m ", lines[i])
        and not lines[i - 1].strip()
        and not lines[i - 2][:1].isspace()
        and not lines[i - 2].rstrip().endswith("::")
    ]
    for i in reversed(starts):
        lines[i:i] = [".. code-block:: shell", ""]


def _gymnasium_docstring(app: Any, what: str, name: str, obj: Any, skip: bool, options: Any) -> bool | None:
    """Leave out the methods whose only docstring is the one they override in Gymnasium (or Gymnasium-Robotics).

    MujocoUR3Env's step/reset/render/close and ContextWindowWrapper's step/reset have none of their own;
    autodoc would show Gymnasium's, which are Google style, not reST (Env.step's breaks the -W build).
    """
    if what != "class" or getattr(obj, "__doc__", None) or "." not in getattr(obj, "__qualname__", ""):
        return None
    owner: Any = importlib.import_module(obj.__module__)
    for part in obj.__qualname__.split(".")[:-1]:
        owner = getattr(owner, part, None)
    if not inspect.isclass(owner):
        return None
    for base in owner.__mro__[1:]:
        if getattr(vars(base).get(name), "__doc__", None):
            return True if base.__module__.split(".")[0] in {"gymnasium", "gymnasium_robotics"} else None
    return None


def setup(app: Any) -> None:
    app.connect("autodoc-process-docstring", _markdown_cards)
    app.connect("autodoc-process-docstring", _command_examples)
    app.connect("autodoc-skip-member", _gymnasium_docstring)
