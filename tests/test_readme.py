"""The README as a user reads it: its quick start runs as written, its results are the recomputed ones."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from sb3_conther import study
from sb3_conther.experiments import report as reports
from tests import test_results_docs as results_docs

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_the_quick_start_runs_as_written(tmp_path: Path) -> None:
    (snippet,) = re.findall(r"```python\n(.*?)```", README, flags=re.DOTALL)
    # What the CONTHER line trains with, after its save and load: hyperparams/conther_v1.yml's settings.
    snippet += """
import json
names = ("gamma", "tau", "batch_size", "gradient_steps", "action_l2", "actor_q", "target_update", "exploration_noise")
settings = {name: getattr(conther, name) for name in names}
settings |= {"train_freq": [conther.train_freq.frequency, conther.train_freq.unit.value]}
settings |= {"noise": conther.action_noise._sigma.tolist()}
settings |= {"learning_rate": conther.lr_schedule(1.0), "n_updates": conther._n_updates}
print("SETTINGS", json.dumps(settings))
"""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", snippet], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "conther_reach.zip").is_file()
    (line,) = [line for line in result.stdout.splitlines() if line.startswith("SETTINGS ")]
    assert json.loads(line.removeprefix("SETTINGS ")) == {
        **dict(gamma=0.98, tau=0.05, batch_size=256, gradient_steps=40, action_l2=1.0, actor_q="min"),
        **dict(target_update="episode", exploration_noise=0.2, train_freq=[1, "episode"], noise=[0.2] * 6),
        "learning_rate": 1e-3,
        "n_updates": 4 * 40,  # the episodes ending at steps 150, 200, 250 and 300 (learning_starts 100)
    }
    printed = result.stdout.split("SETTINGS ")[0]  # the snippet's own output, before the settings
    action = re.findall(r"\[([^\[\]]*)\]", printed)[-1]  # the snippet's last print: one 6-joint action (numpy may wrap it)
    values = [float(v) for v in action.split()]
    assert len(values) == 6 and all(-1.0 <= v <= 1.0 for v in values), action


def test_the_results_table_is_the_one_the_committed_csvs_give() -> None:
    loaded = study.Study.load(ROOT / "studies" / "reach.yml")
    begin, end = reports.README_BEGIN.format(name="reach"), reports.README_END.format(name="reach")
    assert begin in README and end in README, "the README lost its results table's markers"
    published = README.split(begin, 1)[1].split(end, 1)[0].strip()
    assert published == reports.readme_table(loaded), (
        "run `python -m sb3_conther.study report studies/reach.yml --readme README.md`"
    )


def test_every_figure_of_the_results_section_comes_from_the_csvs() -> None:
    """
    Each measured figure of the README's "Results" section, outside its generated table, is written as the
    generated block of a study the section names shows it (docs/results.md's rule for its prose).
    """
    section = README.split("\n## Results\n", 1)[1].split("\n## ", 1)[0]
    named = results_docs._named_studies(section)
    assert "reach" in named and "regimes" in named, named
    begin, end = reports.README_BEGIN.format(name="reach"), reports.README_END.format(name="reach")
    head, rest = section.split(begin, 1)
    masked = results_docs._masked(head + rest.split(end, 1)[1])
    problems = [
        figure
        for match in results_docs.FIGURE.finditer(masked)
        if not any((figure := results_docs._normal(match.group())) in results_docs.generated_figures(name) for name in named)
    ]
    assert not problems, f"README figures not in the blocks of {named}: {problems}"


def test_the_readmes_links_lead_to_files_in_the_repository() -> None:
    """Every relative link and image resolves to a file or folder of the checkout; the README stays short."""
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README)
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert local, "no relative links found"
    for target in local:
        assert (ROOT / target).exists(), f"README links to {target}, which the repository does not have"
    assert len(README.splitlines()) <= 165
