"""The study runner: a grid queued on Optuna's RDB storage, workers that die and runs that come back."""

from __future__ import annotations

import concurrent.futures
import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch as th
import yaml
from sqlalchemy.exc import OperationalError

from sb3_conther import study
from sb3_conther.experiments import report as reports
from sb3_conther.experiments.provenance import cpu_model, source_commit
from sb3_conther.experiments.run_queue import Claim
from sb3_conther.experiments.runs import find_epochs, read_epochs

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
#: A tiny budget of the real protocol: epochs of 2 training episodes (50 steps, 2
#: gradient steps after each), 1 validation episode per epoch.
TINY = {
    "episodes_per_epoch": 2,
    "eval_episodes": 1,
    "hyperparams": str(ROOT / "hyperparams"),
    "overrides": [
        "batch_size:32",
        "gradient_steps:2",
        "learning_starts:10",
        "buffer_size:4000",
    ],
}


def write_study(folder: Path, name: str, groups: list[dict], epochs: int) -> Path:
    path = folder / "studies" / f"{name}.yml"
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = {"study": name, "results": str(folder / "results"), "epochs": epochs, **TINY, "groups": groups}
    path.write_text(yaml.safe_dump(spec))
    return path


def cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, "-m", "sb3_conther.study", *args], capture_output=True, text=True, env=ENV, timeout=timeout
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def queue_rows(spec: Path, storage: str) -> dict[str, tuple[str, int]]:
    """Per run in the queue: its state and how many times a worker claimed it."""
    rows = study.open_queue(study.Study.load(spec), storage).rows()
    return {key: (row["state"], row["attempts"]) for key, row in rows.items()}


def test_study_file_mistakes_say_what_to_change(tmp_path: Path) -> None:
    good = {"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0]}
    spec = write_study(tmp_path, "s", [good], 2)
    assert [cell.key for cell in study.Study.load(spec).cells()] == ["UR3Reach-v0/conther_v1/seed_0"]
    cases = [
        ({"groups": [{**good, "variants": ["conther_v9"]}]}, "no hyperparams/conther_v9.yml"),
        ({"groups": [{**good, "seed": [1]}]}, "unknown keys ['seed']"),
        ({"groups": [good, good]}, "declared twice"),
        ({"epoch": 3}, "unknown keys ['epoch']"),
        ({"groups": [{**good, "overrides": "gamma:0.9"}]}, "'overrides' is a list of rl_zoo3 hyperparameters"),
        ({"groups": [{**good, "overrides": ["gamma=0.9"]}]}, "as 'key:value' strings"),
    ]
    for change, message in cases:
        spec.write_text(yaml.safe_dump({**yaml.safe_load(spec.read_text()), **change}))
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
            study.Study.load(spec)
        spec = write_study(tmp_path, "s", [good], 2)
    with pytest.raises(FileNotFoundError, match=r"give a path, or the name of one the package ships: \[.*'reach'"):
        study.Study.load(tmp_path / "missing.yml")
    # A shipped study by name: the package's file, with its results under the current folder.
    by_name = study.Study.load("reach")
    assert by_name.results == Path.cwd() / "docs" / "results" / "reach" and len(by_name.cells()) == 18
    # The same task twice is fine once the groups have names (e.g. two servos).
    spec = write_study(tmp_path, "s", [{**good, "name": "ideal", "env_kwargs": {"max_joint_acceleration": None}}, good], 2)
    cells = study.Study.load(spec).cells()
    assert [c.key for c in cells] == ["ideal/conther_v1/seed_0", "UR3Reach-v0/conther_v1/seed_0"]
    assert cells[0].env_kwargs == (("max_joint_acceleration", None),) and cells[1].env_kwargs == ()
    # The queue is seed-major, in the file's variant order: a half-run study has all variants at seed 0.
    grid = {**good, "variants": ["td3_her", "conther_v1"], "seeds": [1, 0]}
    keys = [c.key for c in study.Study.load(write_study(tmp_path, "s", [grid], 2)).cells()]
    assert keys == [f"UR3Reach-v0/{v}/seed_{s}" for s in (1, 0) for v in ("td3_her", "conther_v1")]
    assert [
        c.algo for c in study.Study.load(write_study(tmp_path, "s", [{**grid, "variants": ["sb3_td3_her"]}], 2)).cells()
    ] == ["td3"] * 2


def test_a_group_with_nothing_finished_gets_no_empty_table(tmp_path: Path) -> None:
    spec = write_study(tmp_path, "s", [{"task": "UR3Reach-v0", "variants": ["conther_v1", "td3_her"], "seeds": [0, 1]}], 2)
    text, numbers = reports.group_table(study.Study.load(spec), "UR3Reach-v0", "UR3Reach-v0", 2)
    assert numbers == {}
    assert "| variant |" not in text and "Gain" not in text
    assert text.endswith(
        "No results yet (queued or running): conther_v1/seed_0, td3_her/seed_0, conther_v1/seed_1, td3_her/seed_1."
    )


def test_a_resumed_runs_wall_time_is_scaled_to_the_whole_run_and_marked(tmp_path: Path) -> None:
    loaded = study.Study.load(
        write_study(tmp_path, "s", [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0, 1]}], 25)
    )
    folder = tmp_path / "results" / "UR3Reach-v0" / "conther_v1"
    folder.mkdir(parents=True)
    runs = {"seed_0": (1500.0, 25, 25), "seed_1": (1200.0, 25, 20), "seed_2": (3000.0, None, None)}  # seed_2: 0.3.0's files
    runs["seed_3"] = (6.0, 25, 0)  # its worker died after its last epoch: the next one only saved or kept it
    for seed, (wall, epochs, timed) in runs.items():
        info = {"wall_s": wall, "matmul_gflops": 35.0, "torch_threads": 1}
        if epochs is not None:
            info.update(epochs=epochs, epochs_timed=timed)
        (folder / f"{seed}.json").write_text(json.dumps(info))
    lines = reports.compute_table(loaded).splitlines()
    assert "| UR3Reach-v0/conther_v1/seed_0 | 25.0 | 35 |" in lines
    assert "| UR3Reach-v0/conther_v1/seed_1 | 25.0 (from 20 of 25 epochs, resumed) | 35 |" in lines  # 20 min x 25/20
    assert "| UR3Reach-v0/conther_v1/seed_2 | 50.0 | 35 |" in lines
    assert "| UR3Reach-v0/conther_v1/seed_3 | not timed (its 25 epochs ended under an earlier start) | 35 |" in lines
    assert not any("MuJoCo" in line for line in lines)  # none recorded: nothing said
    # Runs of 0.4.0 on record their library versions; the table then counts the MuJoCo releases.
    info = json.loads((folder / "seed_0.json").read_text())
    (folder / "seed_0.json").write_text(json.dumps({**info, "versions": {"mujoco": "4.2.0"}}))
    assert reports.compute_table(loaded).splitlines()[-1] == "MuJoCo of the runs: 4.2.0 (1), not recorded (3)."


def test_the_newest_start_of_a_resumed_run_is_found_by_its_number(tmp_path: Path) -> None:
    for start in (1, 2, 9, 10):  # rl_zoo3's <env>_<n>, one per start
        (tmp_path / "conther" / f"UR3Reach-v0_{start}").mkdir(parents=True)
        (tmp_path / "conther" / f"UR3Reach-v0_{start}" / "epochs.csv").write_text(f"epoch\n{start}\n")
    found = find_epochs(tmp_path)
    assert found is not None and found.parent.name == "UR3Reach-v0_10"


def test_the_papers_headline_numbers_are_quoted_for_point_reaching_only(tmp_path: Path) -> None:
    # The same two committed runs, filed as UR3Reach-v0 (on the ideal servo too), as UR3Circle-v0, and as
    # UR3Reach-v0 under a tighter radius.
    pair = {"variants": ["conther_v1", "td3_her"], "seeds": [0]}
    groups = [
        {"task": "UR3Reach-v0", **pair},
        {"name": "servo", "task": "UR3Reach-v0", "env_kwargs": {"max_joint_acceleration": None}, **pair},
        {"task": "UR3Circle-v0", **pair},
        {"name": "radius", "task": "UR3Reach-v0", "env_kwargs": {"distance_threshold": 0.05}, **pair},
    ]
    loaded = study.Study.load(write_study(tmp_path, "s", groups, 25))
    tables = {}
    for group, task in (
        ("UR3Reach-v0", "UR3Reach-v0"),
        ("servo", "UR3Reach-v0"),
        ("UR3Circle-v0", "UR3Circle-v0"),
        ("radius", "UR3Reach-v0"),
    ):
        for variant in ("conther_v1", "td3_her"):
            target = tmp_path / "results" / group / variant / "seed_0.csv"
            target.parent.mkdir(parents=True)
            target.write_bytes((ROOT / "docs" / "results" / "reach" / "UR3Reach-v0" / variant / "seed_0.csv").read_bytes())
        tables[group], numbers = reports.group_table(loaded, group, task, 25)
    gain = f"- CONTHER-v1 over TD3+HER: {numbers['gain_over_td3_her_pp']:+.1f} pp"
    assert f"{gain} (paper: +28.21)" in tables["UR3Reach-v0"].splitlines()
    assert f"{gain} (paper: +28.21)" in tables["servo"].splitlines()
    for other in ("UR3Circle-v0", "radius"):
        assert gain in tables[other].splitlines() and "(paper: +" not in tables[other]


def test_a_group_named_twice_reports_with_its_first_runs_epochs(tmp_path: Path) -> None:
    groups = [
        {"name": "g", "task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0], "epochs": 3},
        {"name": "g", "task": "UR3Reach-v0", "variants": ["td3_her"], "seeds": [0], "epochs": 5},
    ]
    loaded = study.Study.load(write_study(tmp_path, "s", groups, 25))
    assert reports._groups(loaded) == {"g": ("UR3Reach-v0", 3)}


def test_two_workers_run_the_grid_and_report(tmp_path: Path) -> None:
    # CONTHER-v1 (--algo conther) and SB3's own TD3 + HerReplayBuffer (--algo td3), side by side.
    # A group's overrides reach its runs' rl_zoo3 settings.
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1", "sb3_td3_her"], "seeds": [0], "overrides": ["gamma:0.9"]}]
    spec = write_study(tmp_path, "grid", groups, 2)
    runs = tmp_path / "runs"
    out = cli("run", str(spec), "--runs", str(runs), "--workers", "2", "--heartbeat", "2")
    assert "2 of 2 runs finished" in out.stdout
    results = tmp_path / "results" / "UR3Reach-v0"
    for variant in ("conther_v1", "sb3_td3_her"):
        rows = list(csv.DictReader(open(results / variant / "seed_0.csv")))
        assert [row["epoch"] for row in rows] == ["1", "2"]
        assert [row["episodes"] for row in rows] == ["2", "4"]
        compute = json.loads((results / variant / "seed_0.json").read_text())
        assert compute["wall_s"] > 0 and compute["matmul_gflops"] > 0
        assert compute["epochs"] == compute["epochs_timed"] == 2  # trained in one go
        assert "earlier_starts" not in compute
        assert compute["versions"]["mujoco"] == mujoco.__version__ and compute["versions"]["torch"] == th.__version__
        (config,) = (runs / "grid" / "UR3Reach-v0" / variant / "seed_0").glob("*/*/UR3Reach-v0/config.yml")
        settings = dict(yaml.load(config.read_text(), Loader=yaml.UnsafeLoader))
        assert settings["gamma"] == 0.9 and settings["batch_size"] == 32, settings  # group, then study overrides
    states = queue_rows(spec, f"sqlite:///{(runs / 'grid' / 'study.db').resolve()}")
    assert states == {"UR3Reach-v0/conther_v1/seed_0": ("complete", 1), "UR3Reach-v0/sb3_td3_her/seed_0": ("complete", 1)}
    # The table is the CSVs': recompute the paper's metric by hand.
    summary = (tmp_path / "results" / "summary.md").read_text()
    for variant, label in (("conther_v1", "CONTHER-v1"), ("sb3_td3_her", "SB3 TD3+HER (MultiInputPolicy)")):
        values = read_epochs(results / variant / "seed_0.csv")
        line = next(line for line in summary.splitlines() if line.startswith(f"| {label} |"))
        assert f"| {np.mean(values['success_rate']):.3f} |" in line
    assert (tmp_path / "results" / "UR3Reach-v0.png").stat().st_size > 10_000
    # Started again, the study has nothing to do and trains nothing.
    again = cli("run", str(spec), "--runs", str(runs), "--workers", "1")
    assert "queued 0 runs" in again.stdout
    # On a new machine (no run folders, no queue) the committed CSVs alone say what is done.
    shutil.rmtree(runs)
    fresh = cli("run", str(spec), "--runs", str(runs), "--workers", "1")
    assert "queued 0 runs" in fresh.stdout and "2 of 2 runs finished" in fresh.stdout
    assert not (runs / "grid" / "UR3Reach-v0").exists()  # nothing trained


def test_committed_csvs_decide_what_is_queued_and_only_selects_runs(tmp_path: Path) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1", "td3_her"], "seeds": [0, 1, 2]}]
    spec = write_study(tmp_path, "kept", groups, 3)
    loaded = study.Study.load(spec)
    header = "epoch,episodes,success_rate\n"
    whole = tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_0.csv"
    partial = tmp_path / "results" / "UR3Reach-v0" / "td3_her" / "seed_0.csv"
    for path, rows in ((whole, ["1,2,0.2", "2,4,0.4", "3,6,0.9"]), (partial, ["1,2,0.1", "2,4,0.3"])):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(header + "\n".join(rows) + "\n")
    assert study.committed(loaded, loaded.cells()[0]) and not study.committed(loaded, loaded.cells()[1])
    queue = study.open_queue(loaded, study.default_storage(loaded, tmp_path / "runs"))
    # --only: the seed-2 runs, then every run of td3_her; a run already queued is not queued twice.
    assert study.enqueue(loaded, queue, ["*/seed_2"]) == ["UR3Reach-v0/conther_v1/seed_2", "UR3Reach-v0/td3_her/seed_2"]
    # A whole committed CSV is a finished run; the partial one (2 of 3 epochs) is queued again.
    assert study.enqueue(loaded, queue, ["*/td3_her/*"]) == ["UR3Reach-v0/td3_her/seed_0", "UR3Reach-v0/td3_her/seed_1"]
    assert study.enqueue(loaded, queue) == ["UR3Reach-v0/conther_v1/seed_1"]
    lines = study.status(loaded, study.default_storage(loaded, tmp_path / "runs")).splitlines()
    assert lines[0].startswith("UR3Reach-v0/conther_v1/seed_0: complete") and lines[1] == "UR3Reach-v0/td3_her/seed_0: waiting"
    assert lines[-1] == "1 of 6 runs finished"
    # A trial queued before its CSV came in (from another machine) takes it and trains nothing.
    value = study.run_cell(loaded, loaded.cells()[0], tmp_path / "runs")
    assert value == pytest.approx(np.mean([0.2, 0.4, 0.9]))
    assert not (tmp_path / "runs" / "kept" / "UR3Reach-v0").exists()
    with pytest.raises(ValueError, match=r"--only \*/seed_9 matches none of study kept's 6 runs.*'\*/seed_2'"):
        study.select(loaded, ["*/seed_9"])
    command = [sys.executable, "-m", "sb3_conther.study", "run", str(spec), "--only", "*/sac/*"]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV)
    assert result.returncode == 2 and "matches none of study kept's 6 runs" in result.stderr


class _Died(BaseException):
    """The worker's process ending at a chosen point of publishing its finished run."""


def test_workers_dead_before_and_after_completing_lose_nothing_and_train_nothing_twice(tmp_path: Path) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [3, 4]}]
    spec = write_study(tmp_path, "crash", groups, 2)
    loaded, runs = study.Study.load(spec), tmp_path / "runs"
    storage = study.default_storage(loaded, runs)
    # Nothing beats here but _train_claimed: a run is stale once reaped. Its publish may take up to grace - heartbeat
    # seconds to retry the lost reply (4 s: on a loaded machine one commit can take a second, and 1 s was too short).
    queue = study.open_queue(loaded, storage, heartbeat=1, grace=5)
    after, before = (f"UR3Reach-v0/conther_v1/seed_{seed}" for seed in (3, 4))
    assert study.enqueue(loaded, queue) == [after, before]
    cells = {cell.key: cell for cell in loaded.cells()}
    results = tmp_path / "results" / "UR3Reach-v0" / "conther_v1"

    def die_holding(key: str, then_complete: bool) -> None:
        claim = queue.claim(f"dies:{key[-1]}", [key])
        assert claim is not None and claim.token == 1

        def publish(value: float) -> bool:
            if then_complete:
                assert queue.complete(claim, value) and queue.complete(claim, value)  # a retry matches again
            raise _Died

        with pytest.raises(_Died):
            study.run_cell(loaded, cells[key], runs, publish=publish, token=claim.token)

    # Seed 4's worker dies after staging, before completing: its run may still be its own, so nothing moves.
    die_holding(before, then_complete=False)
    assert study.recover(loaded, queue) == []
    assert sorted(path.name for path in results.iterdir()) == ["seed_4.csv.claim-1.pending", "seed_4.json.claim-1.pending"]
    # Found stale, it goes back to the queue; its dead attempt can no longer complete, so its files go.
    time.sleep(5.5)
    assert queue.reap() == 1 and study.recover(loaded, queue) == []
    assert not list(results.iterdir())
    # A new worker takes it and publishes the finished run under its own claim, training nothing; the reply
    # to its completion is lost once after the update committed, and the retry still finds the run its own.
    claim = queue.claim("w:2", [before])
    assert claim is not None and claim.token == 2
    real_complete = queue.complete

    def complete_reply_lost(held: Claim, value: float) -> bool:
        assert real_complete(held, value)
        queue.complete = real_complete  # type: ignore[method-assign]
        raise OperationalError("UPDATE sb3_conther_runs", {}, ConnectionError("server closed the connection"))

    queue.complete = complete_reply_lost  # type: ignore[method-assign]
    assert study._train_claimed(loaded, queue, claim, cells[before], runs)
    assert sorted(path.name for path in results.iterdir()) == ["seed_4.csv", "seed_4.json"]
    # Seed 3's worker dies after the queue marked its run complete, before moving its results in.
    die_holding(after, then_complete=True)
    assert queue_rows(spec, storage) == {after: ("complete", 1), before: ("complete", 2)}
    assert not study.committed(loaded, cells[after])
    assert reports.read_results(results.parent, 2)[0].get("conther_v1", {}).keys() == {4}  # no staged file is read
    lines = study.status(loaded, storage).splitlines()
    assert lines[0] == f"{after}: complete (its CSV is not in the results here: see the checkout that ran it)"
    # The next start moves seed 3's results in: nothing is trained again.
    again = cli("run", str(spec), "--runs", str(runs), "--workers", "1")
    assert "queued 0 runs" in again.stdout and "2 of 2 runs finished" in again.stdout, again.stdout[-2000:]
    assert sorted(path.name for path in results.iterdir()) == ["seed_3.csv", "seed_3.json", "seed_4.csv", "seed_4.json"]
    assert queue_rows(spec, storage) == {after: ("complete", 1), before: ("complete", 2)}
    for seed in (3, 4):
        folder = runs / "crash" / "UR3Reach-v0" / "conther_v1" / f"seed_{seed}"
        (trained,) = folder.glob("*/*/epochs.csv")  # one rl_zoo3 start each
        assert (results / f"seed_{seed}.csv").read_text() == trained.read_text()
        assert [row["epoch"] for row in csv.DictReader(open(results / f"seed_{seed}.csv"))] == ["1", "2"]
        # The compute of the one training, though seed 4 was published by a worker that trained nothing.
        compute = json.loads((results / f"seed_{seed}.json").read_text())
        assert compute == json.loads((folder / study.COMPUTE).read_text())
        assert compute["epochs"] == compute["epochs_timed"] == 2 and compute["wall_s"] > 1
        assert len((folder / study.STARTS).read_text().splitlines()) == 1  # keeping a finished run is no start


def test_recover_clears_only_dead_attempts_files_and_two_recovers_at_once_move_each_run_in_once(tmp_path: Path) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["td3_her"], "seeds": list(range(40))}]
    loaded = study.Study.load(write_study(tmp_path, "stale", groups, 2))
    storage = f"sqlite:///{tmp_path / 'q.db'}"
    queue = study.open_queue(loaded, storage, heartbeat=1, grace=600)
    cells = {cell.key: cell for cell in loaded.cells()}
    keys = list(cells)
    assert study.enqueue(loaded, queue) == keys
    results = tmp_path / "results" / "UR3Reach-v0" / "td3_her"

    def stage(key: str, token: int, success: float) -> None:
        written = loaded.results_csv(cells[key])
        write_run(study.staged(written, token), success)
        study.staged(written.with_suffix(".json"), token).write_text(json.dumps({"claim": token}))

    def pending() -> list[str]:
        return sorted(path.name for path in results.glob("*.pending"))

    # Seed 0: claim 1 staged, then its worker gave the run back and claim 2 took it and staged too.
    first = queue.claim("w:1", [keys[0]])
    assert first is not None and first.token == 1
    stage(keys[0], 1, 0.1)
    assert queue.release(first)
    second = queue.claim("w:2", [keys[0]])
    assert second is not None and second.token == 2
    stage(keys[0], 2, 0.2)
    # Seed 1: the results already hold it (pulled from the checkout that ran it); a completed attempt here
    # left staged files with other numbers.
    write_run(results / "seed_1.csv", 0.5)
    held = queue.claim("w:3", [keys[1]])
    assert held is not None and queue.complete(held, 0.9)
    stage(keys[1], held.token, 0.9)
    # The later claim's attempt still runs: only the earlier claim's files go; the results' seed 1 stays.
    assert study.recover(loaded, queue) == []
    assert pending() == ["seed_0.csv.claim-2.pending", "seed_0.json.claim-2.pending"]
    assert [row["success_rate"] for row in csv.DictReader(open(results / "seed_1.csv"))] == ["0.5", "0.5"]
    assert not (results / "seed_1.json").exists()
    # Every other seed completes under claim 1, and seed 0 under claim 2; all their workers died before moving
    # their results in. Two recovers at once, each with its own connection, move each run in exactly once.
    assert queue.complete(second, 0.2)
    for seed, key in enumerate(keys[2:], start=2):
        claim = queue.claim(f"w:{seed}", [key])
        assert claim is not None and queue.complete(claim, seed / 100)
        stage(key, claim.token, seed / 100)
    start = threading.Barrier(2)

    def recover_at_once() -> list[str]:
        own = study.open_queue(loaded, storage)
        start.wait()
        return study.recover(loaded, own)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # .result() raises what a recover raised
        moved = [future.result() for future in [pool.submit(recover_at_once) for _ in range(2)]]
    assert not set(moved[0]) & set(moved[1]) and sorted(moved[0] + moved[1]) == sorted([keys[0], *keys[2:]])
    assert pending() == [] and not list(results.glob("*.part"))
    for seed in range(40):
        success = {0: "0.2", 1: "0.5"}.get(seed, str(seed / 100))
        assert {row["success_rate"] for row in csv.DictReader(open(results / f"seed_{seed}.csv"))} == {success}
        if seed != 1:
            assert json.loads((results / f"seed_{seed}.json").read_text()) == {"claim": 2 if seed == 0 else 1}
    assert study.recover(loaded, queue) == []


def test_earlier_starts_are_those_whose_epochs_the_run_kept_under_other_versions(tmp_path: Path) -> None:
    def versions(mujoco: str) -> dict[str, str]:
        return {**study.library_versions(), "mujoco": mujoco}

    starts = [
        {"from_epoch": 0, "versions": versions("4.0.1")},  # left nothing: the run began anew after it
        {"from_epoch": 0, "versions": versions("4.1.0")},  # epochs 1-5
        {"from_epoch": 5, "versions": versions("4.2.0")},  # died before its first checkpoint: kept none
        {"from_epoch": 5, "versions": versions("4.2.0")},  # epochs 6-9
        {"from_epoch": 9, "versions": versions("4.1.0")},  # the last start, to the end
    ]
    lines = [json.dumps(start) for start in starts]
    lines.insert(3, '{"from_epoch": 5, "versi')  # a line cut short by a crash
    (tmp_path / study.STARTS).write_text("\n".join(lines) + "\n")
    assert study.earlier_starts(tmp_path) == [starts[1], starts[3]]
    # The compute table counts the run under each MuJoCo in turn, the return to 4.1.0 included.
    spec = write_study(tmp_path, "mixed", [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0]}], 2)
    info = {"wall_s": 60.0, "matmul_gflops": 50.0, "torch_threads": 1, "epochs": 9, "epochs_timed": 4}
    info.update(versions=starts[-1]["versions"], earlier_starts=study.earlier_starts(tmp_path))
    (tmp_path / "results" / "UR3Reach-v0" / "conther_v1").mkdir(parents=True)
    (tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_0.json").write_text(json.dumps(info))
    assert "MuJoCo of the runs: 4.1.0, then 4.2.0, then 4.1.0 (1)." in reports.compute_table(study.Study.load(spec))
    # Every kept start under the last one's versions: nothing to say.
    same = [{**start, "versions": starts[-1]["versions"]} for start in starts]
    (tmp_path / study.STARTS).write_text("".join(json.dumps(start) + "\n" for start in same))
    assert study.earlier_starts(tmp_path) == []


def test_a_dead_workers_run_goes_back_to_its_place_in_the_queue(tmp_path: Path) -> None:
    spec = write_study(tmp_path, "order", [{"task": "UR3Reach-v0", "variants": ["conther_v1", "td3_her"], "seeds": [0, 1]}], 2)
    loaded = study.Study.load(spec)
    queue = study.open_queue(loaded, study.default_storage(loaded, tmp_path / "runs"), heartbeat=1, grace=2)
    keys = study.enqueue(loaded, queue)
    assert keys == [f"UR3Reach-v0/{v}/seed_{s}" for s in (0, 1) for v in ("conther_v1", "td3_her")]
    # A worker takes the first run, beats once, and dies.
    dead = queue.claim("dead:1")
    assert dead is not None and dead.key == keys[0] and queue.beat(dead)
    assert queue.reap() == 0  # beating: not stale
    time.sleep(2.5)  # past the grace period
    assert queue.reap() == 1
    assert queue_rows(spec, queue.engine.url.render_as_string())[keys[0]] == ("waiting", 1)
    # The next worker gets it first, before seed 1: claims follow the study's order.
    again = queue.claim("alive:2")
    assert again is not None and again.key == keys[0] and again.token == dead.token + 1
    # The dead worker's claim is gone: its beats and its completion match nothing.
    assert not queue.beat(dead) and not queue.complete(dead, 0.5)
    assert queue.beat(again) and queue.complete(again, 0.5)
    assert [queue.claim("alive:2").key for _ in range(3)] == keys[1:]  # type: ignore[union-attr]
    assert queue.claim("alive:2") is None


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def _signal_pending(pid: int, signum: int) -> bool:
    """Whether ``signum`` waits to be delivered to process ``pid`` (a stopped process gets it once continued)."""
    lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    masks = [line.split()[1] for line in lines if line.startswith(("SigPnd:", "ShdPnd:"))]
    return any(int(mask, 16) >> (signum - 1) & 1 for mask in masks)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the training process through /proc")
def test_a_dead_workers_run_is_resumed_by_another_once(tmp_path: Path) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [5]}]
    spec = write_study(tmp_path, "kill", groups, 3)
    runs = tmp_path / "runs"
    loaded = study.Study.load(spec)
    storage = study.default_storage(loaded, runs)
    assert study.enqueue(loaded, study.open_queue(loaded, storage, heartbeat=1, grace=4)) == ["UR3Reach-v0/conther_v1/seed_5"]
    worker = [sys.executable, "-m", "sb3_conther.study", "work", str(spec), "--runs", str(runs), "--storage", storage]
    worker += ["--heartbeat", "1", "--grace", "4"]
    first = subprocess.Popen(worker, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run = runs / "kill" / "UR3Reach-v0" / "conther_v1" / "seed_5"
    deadline = time.monotonic() + 600
    while not (run / "checkpoints" / "epoch_0001").is_dir():
        assert first.poll() is None, "the worker ended before it was killed"
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.05)
    os.kill(first.pid, signal.SIGKILL)  # the worker only: its training process must notice and stop
    first.wait()
    deadline = time.monotonic() + 30
    while _processes_mentioning(str(run)):
        assert time.monotonic() < deadline, "the training process outlived its worker"
        time.sleep(0.2)
    # status tells the dead run's holder and checkpointed epochs (it is still 'running' until found stale).
    line = r"UR3Reach-v0/conther_v1/seed_5: running \([^)]+:\d+, claim 1\), [1-3] of 3 epochs"
    assert re.search(line, study.status(loaded, storage, runs))
    second = subprocess.run(worker, env=ENV, capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "1 runs finished" in second.stdout
    log = (run / "train.log").read_text()
    # Once, from the last checkpoint the dead run left (epoch 1, or later if it ran on before it noticed).
    resumed = re.findall(r"sb3_conther: resuming from the end of epoch (\d+)", log)
    # (The tiny run may finish its 3 epochs in the second it takes to notice: then it resumes from its last
    # epoch only to save its model, or, saved already, is kept and nothing resumes.)
    assert len(resumed) <= 1 and set(resumed) <= {"1", "2", "3"}, log[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_5.csv")))
    assert [row["epoch"] for row in rows] == ["1", "2", "3"]
    # Its wall time is the second worker's, over the epochs after the checkpoint (none for a kept run), and says so.
    compute = json.loads((tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_5.json").read_text())
    assert compute["epochs"] == 3 and compute["epochs_timed"] == (3 - int(resumed[0]) if resumed else 0)
    assert [row["episodes"] for row in rows] == ["2", "4", "6"]
    # Claimed twice (the dead worker, then the second), complete once: nothing lost, nothing twice.
    assert queue_rows(spec, storage) == {"UR3Reach-v0/conther_v1/seed_5": ("complete", 2)}


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the training process through /proc")
def test_ctrl_c_gives_the_run_back_at_once_and_the_same_command_continues_it(tmp_path: Path) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [6]}]
    spec = write_study(tmp_path, "stop", groups, 3)
    runs = tmp_path / "runs"
    # A grace period longer than the test: the run can come back only by being given back.
    command = [sys.executable, "-m", "sb3_conther.study", "run", str(spec), "--runs", str(runs), "--workers", "1"]
    command += ["--heartbeat", "1", "--grace", "3600"]
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = subprocess.Popen(command, env=ENV, start_new_session=True, **pipes)
    run = runs / "stop" / "UR3Reach-v0" / "conther_v1" / "seed_6"
    deadline, training = time.monotonic() + 600, []
    while not (run / "checkpoints" / "epoch_0001").is_dir():
        assert first.poll() is None, first.communicate()
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        training = training or _processes_mentioning(str(run))
        time.sleep(0.01)
    # The training is frozen at its first checkpoint until its worker has stopped it: a tiny epoch takes less
    # time than the stop takes to reach it, and on a fast machine the run would end before it was stopped.
    (pid,) = training or _processes_mentioning(str(run))
    os.kill(pid, signal.SIGSTOP)
    try:
        # SIGTERM to the command alone (Ctrl-C in a terminal reaches its worker and training as well): the
        # command stops its worker, and the worker its training, before it gives the run back.
        os.kill(first.pid, signal.SIGTERM)
        deadline = time.monotonic() + 60
        while not _signal_pending(pid, signal.SIGTERM):
            assert time.monotonic() < deadline, "the worker sent its training no SIGTERM"
            time.sleep(0.01)
    finally:
        os.kill(pid, signal.SIGCONT)  # it runs again only to end, from the SIGTERM
    out, err = first.communicate(timeout=60)
    assert first.returncode != 0
    assert "stopped; each worker said above what became of its run" in err, out[-2000:] + err[-2000:]
    assert "UR3Reach-v0/conther_v1/seed_6: interrupted; given back to the queue" in out, out[-2000:] + err[-2000:]
    assert not _processes_mentioning(str(run))  # the training ended with its worker, not a second later
    storage = study.default_storage(study.Study.load(spec), runs)
    assert queue_rows(spec, storage) == {"UR3Reach-v0/conther_v1/seed_6": ("waiting", 0)}  # no attempt spent
    # Its first start is on record; say it ran under MuJoCo 4.1.0, as an older venv of this checkout would have.
    (first_start,) = [json.loads(line) for line in (run / "starts.jsonl").read_text().splitlines()]
    # Each start names the machine and the code it ran on, beside the library versions.
    here = {"cpu": cpu_model(), "commit": source_commit()}
    assert first_start == {"from_epoch": 0, "versions": study.library_versions(), **here}
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", first_start["commit"]) and "family" in first_start["cpu"]
    first_start["versions"]["mujoco"] = "4.1.0"
    (run / "starts.jsonl").write_text(json.dumps(first_start) + "\n")
    again = cli(*command[3:], timeout=600)
    assert "1 of 1 runs finished" in again.stdout
    resumed = re.findall(r"sb3_conther: resuming from the end of epoch (\d+)", (run / "train.log").read_text())
    assert len(resumed) == 1 and resumed[0] in {"1", "2"}
    rows = list(csv.DictReader(open(tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_6.csv")))
    assert [row["episodes"] for row in rows] == ["2", "4", "6"]
    assert queue_rows(spec, storage) == {"UR3Reach-v0/conther_v1/seed_6": ("complete", 1)}
    # The JSON holds the last start's versions and names the earlier one, whose epochs it kept.
    compute = json.loads((tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_6.json").read_text())
    assert compute["versions"] == study.library_versions() and compute["earlier_starts"] == [first_start]
    assert (compute["cpu"], compute["commit"]) == (cpu_model(), source_commit())
    assert f"MuJoCo of the runs: 4.1.0, then {mujoco.__version__} (1)." in reports.compute_table(study.Study.load(spec))


def test_committed_results_match_the_published_tables() -> None:
    """
    docs/results.md's study blocks are, line for line, what `study report --docs` writes from the committed CSVs
    (no line more, none missing, same order), and no study whose results hold CSVs lacks its block.

    The checker, and the check of the prose around the blocks, are in tests/test_results_docs.py.
    """
    from tests.test_results_docs import block_problems

    text = (ROOT / "docs" / "results.md").read_text()
    assert reports.DOCS_BEGIN.format(name="reach") in text, "docs/results.md publishes no reach block"
    problems = block_problems(text)
    assert not problems, "\n".join(problems)


def test_sb3_td3_her_is_sb3_alone_on_the_same_protocol() -> None:
    """hyperparams/sb3_td3_her.yml: SB3's MultiInputPolicy and HerReplayBuffer, otherwise td3_her.yml's settings."""
    import rl_zoo3.exp_manager as exp_manager
    from stable_baselines3 import HerReplayBuffer

    def load(name: str) -> dict:
        with open(ROOT / "hyperparams" / f"{name}.yml") as file:
            return yaml.load(file, Loader=yaml.UnsafeLoader)

    mine, theirs = load("sb3_td3_her"), load("td3_her")
    assert set(mine) == set(theirs)
    for env_id, params in mine.items():
        assert params["policy"] == "MultiInputPolicy" and "env_wrapper" not in params
        assert eval(params["policy_kwargs"], vars(exp_manager)) == {"net_arch": [256, 256, 256]}
        assert eval(params["replay_buffer_class"], vars(exp_manager)) is HerReplayBuffer  # rl_zoo3's own eval
        assert eval(params["replay_buffer_kwargs"]) == {"n_sampled_goal": 4, "goal_selection_strategy": "future"}
        # Everything but the policy, the buffer and CONTHER's own keys is the TD3+HER variant's.
        skip = {"policy", "policy_kwargs", "replay_buffer_class", "replay_buffer_kwargs", "target_update"}
        assert {k: v for k, v in params.items() if k not in skip} == {
            k: v for k, v in theirs[env_id].items() if k not in skip
        }, env_id
    assert study.VARIANT_ALGOS["sb3_td3_her"] == "td3"


def test_sb3_tqc_her_differs_from_tqc_context_only_in_policy_and_buffer() -> None:
    """hyperparams/sb3_tqc_her.yml, the TQC learning check's baseline (studies/tqc.yml)."""
    import rl_zoo3.exp_manager as exp_manager
    from stable_baselines3 import HerReplayBuffer

    def load(name: str) -> dict:
        with open(ROOT / "hyperparams" / f"{name}.yml") as file:
            return yaml.load(file, Loader=yaml.UnsafeLoader)

    mine, theirs = load("sb3_tqc_her"), load("tqc_context")
    tasks = {c.task for c in study.Study.load(ROOT / "studies" / "tqc.yml").cells()}
    assert tasks == {"UR3Reach-v0", "FetchReach-v4"} and tasks <= set(mine) and tasks <= set(theirs)
    for env_id in tasks:
        params, context = mine[env_id], theirs[env_id]
        assert params["policy"] == "MultiInputPolicy" and "env_wrapper" not in params
        assert eval(params["replay_buffer_class"], vars(exp_manager)) is HerReplayBuffer
        assert context["replay_buffer_class"] == "sb3_conther.ContextHerReplayBuffer"
        # The same network sizes; the context policy's own settings (concat_last_step) aside.
        ours = eval(context["policy_kwargs"], vars(exp_manager))
        ours.pop("concat_last_step", None)
        assert eval(params["policy_kwargs"], vars(exp_manager)) == ours, env_id
        skip = {"policy", "policy_kwargs", "replay_buffer_class", "env_wrapper"}
        assert {k: v for k, v in params.items() if k not in skip} == {k: v for k, v in context.items() if k not in skip}, (
            env_id
        )
    assert study.VARIANT_ALGOS["tqc_context"] == study.VARIANT_ALGOS["sb3_tqc_her"] == "tqc"


def test_a_task_this_venv_cannot_run_stops_the_study_before_anything_is_queued(tmp_path: Path) -> None:
    import mujoco

    runs = tmp_path / "runs"
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0], "env_kwargs": {"control_dt": -1}}]
    result = subprocess.run(
        [sys.executable, "-m", "sb3_conther.study", "run", str(write_study(tmp_path, "bad", groups, 1)), "--runs", str(runs)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
        cwd=ROOT,
    )
    assert result.returncode != 0 and "study bad: UR3Reach-v0 does not run here (TypeError" in result.stderr, result.stderr
    assert not runs.exists()  # no queue, no run folder
    if tuple(int(p) for p in mujoco.__version__.split(".")[:2]) >= (3, 12):  # this venv is not .venv-fetch
        fetch = subprocess.run(
            [sys.executable, "-m", "sb3_conther.study", "work", str(ROOT / "studies" / "fetch.yml"), "--runs", str(runs)],
            capture_output=True,
            text=True,
            env=ENV,
            timeout=300,
            cwd=ROOT,
        )
        assert fetch.returncode != 0 and "Fetch tasks need mujoco < 3.12" in fetch.stderr
        assert "make setup-fetch" in fetch.stderr
        assert not runs.exists()


def write_run(path: Path, success: float, epochs: int = 2) -> None:
    """A run's epochs CSV whose every epoch has the same success rates."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = "epoch,timesteps,episodes,success_rate,final_success_rate,mean_reward,mean_episode_return,actor_loss,critic_loss"
    rows = [f"{e},{e * 100},{e * 2},{success},{success},0,0,0,0" for e in range(1, epochs + 1)]
    path.write_text("\n".join([header, *rows]) + "\n")


def test_a_factorial_study_reports_cells_main_effects_interactions_and_contrasts(tmp_path: Path) -> None:
    # Success of a cell: 0.2 + 0.3 [b1] + 0.1 [c1] + 0.2 [b1 and c1], seed s adds 0.01 s; a has no effect.
    factors = {"a": ["a0", "a1"], "b": ["b0", "b1"], "c": ["c0", "c1"]}
    groups, truth = [], {}
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                name = f"a{a}-b{b}-c{c}"
                truth[name] = 0.2 + 0.3 * b + 0.1 * c + 0.2 * b * c
                group = {"name": name, "task": "UR3Reach-v0", "variants": ["td3_her"], "seeds": [0, 1, 2]}
                group["levels"] = {"a": f"a{a}", "b": f"b{b}", "c": f"c{c}"}
                if name == "a0-b0-c0":  # held by another study: read there, never queued
                    group["reuse"] = str(tmp_path / "other" / "UR3Reach-v0")
                groups.append(group)
    path = write_study(tmp_path, "fact", groups, 2)
    spec = yaml.safe_load(path.read_text())
    spec.update(factors=factors, contrasts=[["a1-b1-c1", "a0-b0-c0"]])
    path.write_text(yaml.safe_dump(spec))
    loaded = study.Study.load(path)
    for name, value in truth.items():
        folder = tmp_path / "other" / "UR3Reach-v0" if name == "a0-b0-c0" else tmp_path / "results" / name
        for seed in (0, 1, 2):
            write_run(folder / "td3_her" / f"seed_{seed}.csv", value + 0.01 * seed)
    text = reports.factorial_report(loaded)
    lines = text.splitlines()
    assert "| a0-b0-c0 | a0 | b0 | c0 | 3 (0, 1, 2) | 0.210 [0.200, 0.220] | 0.210 [0.200, 0.220] |" in lines
    assert "| a1-b1-c1 | a1 | b1 | c1 | 3 (0, 1, 2) | 0.810 [0.800, 0.820] | 0.810 [0.800, 0.820] |" in lines
    # By hand: b's main effect is 30 + 20/2 = 40 pp, c's 10 + 20/2 = 20 pp, a's 0; b x c is 20 pp.
    effects = {line.split(":")[0]: line.split(": ")[1] for line in lines if line.startswith("- ")}
    assert effects["- a (a0 -> a1)"].startswith("+0.0 [")
    assert effects["- b (b0 -> b1)"].startswith("+40.0 [")
    assert effects["- c (c0 -> c1)"].startswith("+20.0 [")
    assert effects["- b x c"].startswith("+20.0 [") and effects["- b x c"].endswith("(its interval excludes 0)")
    assert effects["- a x b"].startswith("+0.0 [") and "excludes" not in effects["- a x b"]
    assert effects["- a1-b1-c1 minus a0-b0-c0"].startswith("+60.0 [")
    # The reused run is finished, so nothing queues it; the others are queued.
    added = study.enqueue(loaded, study.open_queue(loaded, f"sqlite:///{tmp_path / 'q.db'}"))
    assert not any(key.startswith("a0-b0-c0/") for key in added)
    with pytest.raises(RuntimeError, match="reuses the runs in"):
        study.run_cell(loaded, next(c for c in loaded.cells() if c.group == "a0-b0-c0"), tmp_path / "runs")


def test_factorial_study_mistakes_say_what_to_change(tmp_path: Path) -> None:
    group = {"name": "x", "task": "UR3Reach-v0", "variants": ["td3_her"], "seeds": [0], "levels": {"a": "a0"}}
    path = write_study(tmp_path, "fact", [group], 2)
    spec = yaml.safe_load(path.read_text())
    for change, message in [
        ({"factors": {"a": ["a0", "a1"], "b": ["b0", "b1"]}}, r"'levels' names a level of every factor \(a, b\)"),
        ({"factors": {"a": ["a0", "a1"]}, "contrasts": [["x", "y"]]}, "contrast item 'y' names no run set"),
        ({"factors": {"a": ["a0", "a1"]}, "contrasts": [["x"]]}, r"a contrast is a pair \[ours, baseline\]"),
        (
            {"factors": {"a": ["a0", "a1"]}, "groups": [{**group, "variants": ["td3_her", "conther_v1"]}]},
            "a group is one cell: give it one variant",
        ),
        (
            {"factors": {"a": ["a0", "a1"]}, "groups": [group, {**group, "variants": ["conther_v1"]}]},
            "a group is one cell: name 'x' is taken already",
        ),
        (
            {"factors": {"a": ["a0", "a1"]}, "groups": [{**group, "reuse": "x", "overrides": ["gamma:0.9"]}]},
            "trains nothing: drop its overrides",
        ),
    ]:
        path.write_text(yaml.safe_dump({**spec, **change}))
        with pytest.raises(ValueError, match=message):
            study.Study.load(path)


def test_the_decomposition_study_declares_the_full_factorial_and_reuses_the_reach_corners() -> None:
    loaded = study.Study.load(ROOT / "studies" / "decomposition.yml")
    cells = {group["name"]: group for group in loaded.groups}
    assert reports._design(loaded, reports._cell_runs(loaded, 5)) is not None  # all 8 corners declared
    reused = {name: cells[name]["variants"][0] for name in loaded.reused}
    assert reused == {"mlp-td3-delayed": "sb3_td3_her", "transformer-paper-episode": "td3_her", "conther_v1": "conther_v1"}
    for name in loaded.reused:
        assert loaded.group_results(name) == ROOT / "docs" / "results" / "reach" / "UR3Reach-v0"
    # 8 factorial + 3 LayerNorm + 1 frame stack + CONTHER-v1, each at seeds 0-2, first seed 0 everywhere.
    keys = [cell.key for cell in loaded.cells()]
    assert len(keys) == 13 * 3 and all(key.endswith("seed_0") for key in keys[:13])


def test_status_before_any_run_stores_nothing_and_live_beats_keep_the_run(tmp_path: Path) -> None:
    spec = write_study(tmp_path, "peek", [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0]}], 2)
    loaded = study.Study.load(spec)
    storage = study.default_storage(loaded, tmp_path / "runs")
    assert study.status(loaded, storage).splitlines()[0] == "UR3Reach-v0/conther_v1/seed_0: not queued"
    # status stored no settings: the first run's own are taken.
    # A 2 s beat: lost after 2 s without one, so a starved machine may hold the beating thread back a second.
    queue = study.open_queue(loaded, storage, heartbeat=2.0, grace=4.0)
    assert (queue.heartbeat, queue.grace) == (2.0, 4.0)
    study.enqueue(loaded, queue)
    claim = queue.claim("w:1")
    assert claim is not None
    # At the smallest grace allowed (two heartbeats) a live worker keeps its run: never lost while it beats.
    from sb3_conther.experiments.run_queue import Heartbeat

    done = iter([1, 1, 1, 1])  # the run's epochs at each beat; then its folder is caught mid-write

    def progress() -> int:
        return next(done)  # StopIteration after four beats: a beat must still go through without them

    beats = Heartbeat(queue, claim, progress)
    try:
        deadline = time.monotonic() + 6
        while time.monotonic() < deadline:
            assert beats.lost() is None
            time.sleep(0.02)
    finally:
        beats.stop()
    assert queue.reap() == 0 and queue.rows()[claim.key]["state"] == "running"
    # The beats carried the epochs: status shows them with no run folder here (the run is on another machine).
    assert queue.rows()[claim.key]["epochs"] == 1
    line = study.status(loaded, storage, tmp_path / "elsewhere").splitlines()[0]
    assert line == "UR3Reach-v0/conther_v1/seed_0: running (w:1, claim 1), 1 of 2 epochs", line


def test_a_queue_made_before_beats_carried_epochs_gains_the_column_and_keeps_its_runs(tmp_path: Path) -> None:
    import sqlite3

    spec = write_study(tmp_path, "old", [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0, 1]}], 2)
    loaded = study.Study.load(spec)
    storage = study.default_storage(loaded, tmp_path / "runs")
    path = storage.removeprefix("sqlite:///")
    with sqlite3.connect(path) as connection:  # the tables as 0.4.0's first queue made them: no epochs column
        connection.executescript(
            """
            CREATE TABLE sb3_conther_studies (name VARCHAR(200) PRIMARY KEY, heartbeat FLOAT NOT NULL,
                grace FLOAT NOT NULL, max_attempts INTEGER NOT NULL);
            CREATE TABLE sb3_conther_runs (study VARCHAR(200), key VARCHAR(500), rank INTEGER NOT NULL,
                state VARCHAR(16) NOT NULL, claim INTEGER NOT NULL, attempts INTEGER NOT NULL, owner VARCHAR(200),
                beat_at FLOAT, value FLOAT, note TEXT, PRIMARY KEY (study, key));
            INSERT INTO sb3_conther_studies VALUES ('old', 60.0, 300.0, 6);
            INSERT INTO sb3_conther_runs VALUES ('old', 'UR3Reach-v0/conther_v1/seed_0', 0, 'complete', 1, 1, NULL,
                1.0, 0.5, NULL);
            """
        )
    # status reads it as it is, adding nothing; opening it adds the column.
    lost = "its CSV is not in the results here: see the checkout that ran it"
    assert study.status(loaded, storage).splitlines()[:2] == [
        f"UR3Reach-v0/conther_v1/seed_0: complete ({lost})",
        "UR3Reach-v0/conther_v1/seed_1: not queued",
    ]
    queue = study.open_queue(loaded, storage)
    assert study.enqueue(loaded, queue) == ["UR3Reach-v0/conther_v1/seed_1"]
    rows = queue.rows()
    assert (rows["UR3Reach-v0/conther_v1/seed_0"]["value"], rows["UR3Reach-v0/conther_v1/seed_0"]["epochs"]) == (0.5, None)
    claim = queue.claim("w:1")
    assert claim is not None and claim.key == "UR3Reach-v0/conther_v1/seed_1" and queue.beat(claim, 2)
    assert queue.rows()[claim.key]["epochs"] == 2
    assert study.open_queue(loaded, storage).rows()[claim.key]["epochs"] == 2  # opened again: nothing added twice


def _write_run(folder: Path, seed: int, epochs: int, diagnostics: bool, versions: dict[str, str] | None = None) -> None:
    """A finished run's CSV (success rising 0.1 an epoch) and JSON, with or without the diagnostics columns."""
    from sb3_conther.protocol.callbacks import DIAGNOSTICS, EPOCH_FIELDS

    folder.mkdir(parents=True, exist_ok=True)
    fields = EPOCH_FIELDS if diagnostics else [key for key in EPOCH_FIELDS if key not in DIAGNOSTICS]
    with open(folder / f"seed_{seed}.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(fields)
        for epoch in range(1, epochs + 1):
            values = {"epoch": epoch, "timesteps": 100 * epoch, "episodes": 2 * epoch, "success_rate": 0.1 * epoch}
            values |= {"final_success_rate": 0.1 * epoch, "saturated_share": 0.5 + seed / 10, "mean_abs_action": 0.9}
            values |= {"overestimation": 4.0 * seed, "final_distance": 0.05}
            writer.writerow([values.get(key, 0.0) for key in fields])
    info: dict[str, object] = {"wall_s": 60.0, "matmul_gflops": 50.0, "torch_threads": 1}
    if versions:
        info["versions"] = versions
    (folder / f"seed_{seed}.json").write_text(json.dumps(info))


def test_the_report_shows_the_diagnostics_beside_success_and_says_where_versions_differ(tmp_path: Path) -> None:
    groups = [
        {"name": "new", "task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0, 1]},
        {"name": "old", "task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [0]},
    ]
    loaded = study.Study.load(write_study(tmp_path, "diag", groups, 5))
    results = tmp_path / "results"
    _write_run(results / "new" / "conther_v1", 0, 5, True, {"mujoco": "4.2.0", "torch": "2.13.0"})
    _write_run(results / "new" / "conther_v1", 1, 5, True, {"mujoco": "4.2.0", "torch": "2.13.0"})
    _write_run(results / "old" / "conther_v1", 0, 5, False, {"mujoco": "4.1.0", "torch": "2.13.0"})
    table = reports.diagnostics_table(loaded)
    rows = [line for line in table.splitlines() if line.startswith("| new/")]
    # Means over the last 5 epochs, then over seeds: saturation 0.5 and 0.6, overestimation 0 and 4.
    assert rows == ["| new/conther_v1 | 2 | 0.300 [0.300, 0.300] | 0.550 [0.500, 0.600] | 0.900 [0.900, 0.900] "
                    "| 2.00 [0.00, 4.00] | 0.050 [0.050, 0.050] |"]  # fmt: skip
    assert "old/" not in table  # its CSV has no diagnostics: no row rather than a row of n/a
    assert reports.versions_note(loaded).splitlines()[-1] == "- mujoco: 4.1.0 (old/conther_v1); 4.2.0 (new/conther_v1)"
    assert "torch" not in reports.versions_note(loaded)  # the same everywhere: not said
    # A CSV with an empty cell (a column an older version left blank for an epoch) reads as NaN.
    path = results / "old" / "conther_v1" / "seed_0.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0] + ",q_start", *(line + "," for line in lines[1:])]) + "\n")
    assert np.isnan(read_epochs(path)["q_start"]).all() and len(read_epochs(path)["epoch"]) == 5
    # And the whole report carries both sections.
    text = reports.report(loaded)
    assert "Diagnostics of the deterministic validation actions" in text and "different library versions" in text
