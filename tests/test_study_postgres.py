"""Studies across machines: the queue on a real PostgreSQL server, workers in separate processes."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from sb3_conther import study
from tests.postgres import CuttableProxy, postgres_server, server_binaries
from tests.test_study import ENV, queue_rows, write_study

pytestmark = pytest.mark.skipif(
    server_binaries() is None, reason="no PostgreSQL server binaries here (Debian: apt-get install postgresql)"
)


@pytest.fixture(scope="module")
def postgres() -> Iterator[str]:
    pytest.importorskip("psycopg", reason="the cluster extra (pip install 'sb3-conther[cluster]') is not installed")
    with postgres_server() as url:
        yield url


def worker(spec: Path, runs: Path, storage: str, **kwargs: object) -> subprocess.Popen:
    command = [sys.executable, "-m", "sb3_conther.study", "work", str(spec), "--runs", str(runs), "--storage", storage]
    return subprocess.Popen(command, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)  # type: ignore[call-overload]


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                status = (entry / "status").read_text()
            except OSError:
                continue
            if re.search(rf"^PPid:\s+{pid}$", status, re.MULTILINE):
                found.append(int(entry.name))
    return found


def wait_for(condition: object, what: str, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"{what}: not within {timeout:.0f} s"
        time.sleep(0.1)


def zoo_runs(run: Path) -> list[Path]:
    """The rl_zoo3 run folders of a study run: one per training process started for it."""
    return sorted(run.glob("*/UR3Reach-v0_*"))


def test_two_run_commands_started_together_train_every_run_exactly_once(tmp_path: Path, postgres: str) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1", "sb3_td3_her"], "seeds": [0, 1]}]
    spec = write_study(tmp_path, "pg_grid", groups, 2)
    runs = tmp_path / "runs"
    command = [sys.executable, "-m", "sb3_conther.study", "run", str(spec), "--runs", str(runs), "--storage", postgres]
    command += ["--workers", "1", "--heartbeat", "2"]
    both = [subprocess.Popen(command, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in (0, 1)]
    outputs = [process.communicate(timeout=900)[0] for process in both]
    assert [process.returncode for process in both] == [0, 0], "\n".join(out[-3000:] for out in outputs)
    queued = [int(re.search(r"queued (\d+) runs", out).group(1)) for out in outputs]  # type: ignore[union-attr]
    assert sum(queued) == 4, outputs  # each run queued by one of the two
    keys = [f"UR3Reach-v0/{v}/seed_{s}" for s in (0, 1) for v in ("conther_v1", "sb3_td3_her")]
    # Every run claimed once and complete: two workers, nothing twice, nothing lost.
    assert queue_rows(spec, postgres) == {key: ("complete", 1) for key in keys}
    finished = [int(n) for out in outputs for n in re.findall(r"worker \S+: (\d+) runs finished", out)]
    assert sum(finished) == 4 and len(finished) == 2
    for key in keys:
        group, variant, seed = key.split("/")
        assert len(zoo_runs(runs / "pg_grid" / group / variant / seed)) == 1, key  # one training process
        rows = list(csv.DictReader(open(tmp_path / "results" / group / variant / f"{seed}.csv")))
        assert [row["epoch"] for row in rows] == ["1", "2"]


def test_a_killed_workers_run_is_finished_by_the_other_from_its_checkpoint_once(tmp_path: Path, postgres: str) -> None:
    # Ten epochs: the first worker is killed right after its first checkpoint, long before its run could end
    # (a quiet machine writes a few more of these tiny epochs between the poll that sees one and the kill).
    epochs = 10
    spec = write_study(tmp_path, "pg_kill", [{"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [3]}], epochs)
    runs = tmp_path / "runs"
    loaded = study.Study.load(spec)
    assert study.enqueue(loaded, study.open_queue(loaded, postgres, heartbeat=1, grace=4)) == ["UR3Reach-v0/conther_v1/seed_3"]
    run = runs / "pg_kill" / "UR3Reach-v0" / "conther_v1" / "seed_3"
    first = worker(spec, runs, postgres)
    wait_for(lambda: queue_rows(spec, postgres)["UR3Reach-v0/conther_v1/seed_3"][0] == "running", "the first claim")
    second = worker(spec, runs, postgres)  # nothing waits: it watches the running run
    # Any whole epoch folder: only the last two are kept, so a slow poll may see epoch_0002 first. Not
    # epoch_0001.tmp, the one being written: killed then, the run has no checkpoint and starts anew.
    whole = "epoch_[0-9][0-9][0-9][0-9]"
    wait_for(lambda: any((run / "checkpoints").glob(whole)) or first.poll() is not None, "a first checkpoint")
    training = children(first.pid)
    os.kill(first.pid, signal.SIGKILL)
    assert first.wait() == -signal.SIGKILL, "the first worker ended before it was killed"
    assert training, "no training process under the first worker"
    wait_for(lambda: not any(Path(f"/proc/{pid}").exists() for pid in training), "the orphaned training process to exit", 30)
    out = second.communicate(timeout=900)[0]
    assert second.returncode == 0, out[-3000:]
    assert "1 runs finished" in out
    log = (run / "train.log").read_text()
    resumed = re.findall(r"sb3_conther: resuming from the end of epoch (\d+)", log)
    assert len(resumed) == 1 and 1 <= int(resumed[0]) < epochs, log[-3000:]  # from a checkpoint, once
    assert len(zoo_runs(run)) == 2  # the killed process and the second worker's, no third
    assert queue_rows(spec, postgres) == {"UR3Reach-v0/conther_v1/seed_3": ("complete", 2)}
    rows = list(csv.DictReader(open(tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_3.csv")))
    assert [row["epoch"] for row in rows] == [str(n) for n in range(1, epochs + 1)]
    assert [row["episodes"] for row in rows] == [str(2 * n) for n in range(1, epochs + 1)]


ENQUEUE = """
import json, sys, time
from sb3_conther import study
loaded = study.Study.load(sys.argv[1])
queue = study.open_queue(loaded, sys.argv[2])
while time.time() < float(sys.argv[3]):
    pass
print(json.dumps(study.enqueue(loaded, queue)))
"""


def test_two_enqueues_at_once_queue_each_run_once(tmp_path: Path, postgres: str) -> None:
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1", "td3_her"], "seeds": list(range(15))}]
    spec = write_study(tmp_path, "pg_enqueue", groups, 2)
    start = f"{time.time() + 3:.3f}"  # both processes are connected and spinning by then
    both = [
        subprocess.Popen(
            [sys.executable, "-c", ENQUEUE, str(spec), postgres, start], env=ENV, stdout=subprocess.PIPE, text=True
        )
        for _ in (0, 1)
    ]
    added = [json.loads(process.communicate(timeout=120)[0]) for process in both]
    assert sum(len(keys) for keys in added) == 30 and not set(added[0]) & set(added[1])
    assert queue_rows(spec, postgres) == {key: ("waiting", 0) for key in added[0] + added[1]}


def test_the_reordering_interleaving_replayed_trains_nothing_twice_and_completes_nothing_untrained(
    tmp_path: Path, postgres: str
) -> None:
    """
    0.3.0's hazard: ``run`` rewrote the waiting runs' keys one by one while a worker took one in between.

    Replayed step by step on the new queue: a dead worker's run comes back, a second ``run`` enqueues
    while two workers claim between its inserts. Keys never move: every run is claimed by one live
    holder, the dead worker's claim matches nothing, and only a holder can complete.
    """
    groups = [{"task": "UR3Reach-v0", "variants": ["conther_v1", "td3_her"], "seeds": [0, 1]}]
    spec = write_study(tmp_path, "pg_order", groups, 2)
    loaded = study.Study.load(spec)
    queue = study.open_queue(loaded, postgres, heartbeat=1, grace=2)
    keys = [cell.key for cell in loaded.cells()]
    ranks = {key: rank for rank, key in enumerate(keys)}
    assert queue.enqueue(keys[2:], ranks) == keys[2:]  # a first `run` that queued the seed-1 runs only
    dead = queue.claim("dead:1")
    assert dead is not None and dead.key == keys[2]
    time.sleep(2.5)
    assert queue.reap() == 1  # its run is waiting again, with its own key, at its rank
    # A second `run` queues the seed-0 runs one insert at a time; two workers claim in between.
    other = study.open_queue(loaded, postgres)  # as another process would: the stored settings
    assert (other.heartbeat, other.grace) == (1, 2)
    assert other.enqueue([keys[0]], ranks) == [keys[0]]
    a = queue.claim("a:2")
    assert other.enqueue([keys[1]], ranks) == [keys[1]]
    b = queue.claim("b:3")
    assert other.enqueue(keys, ranks) == []  # everything is queued: nothing again
    assert a is not None and b is not None and (a.key, b.key) == (keys[0], keys[1])
    rows = queue.rows()
    assert [rows[key]["state"] for key in keys] == ["running", "running", "waiting", "waiting"]
    # The dead worker cannot beat or complete the run it lost; the run is claimed again by a live one.
    assert not queue.beat(dead) and not queue.complete(dead, 1.0)
    c, d = queue.claim("c:4"), queue.claim("d:5")
    assert c is not None and d is not None and (c.key, d.key) == (keys[2], keys[3]) and c.token == dead.token + 1
    assert not queue.complete(dead, 1.0) and queue.complete(c, 0.5)
    # A stopped worker gives its run back (only the holder can), and the next claim takes it at once.
    assert not queue.release(dead) and queue.release(d)
    e = queue.claim("e:6")
    assert e is not None and e.key == keys[3] and e.token == d.token + 1
    assert queue_rows(spec, postgres) == {
        keys[0]: ("running", 1),
        keys[1]: ("running", 1),
        keys[2]: ("complete", 2),
        keys[3]: ("running", 1),
    }
    # Other settings for the same study are refused, with what to do.
    with pytest.raises(ValueError, match=r"started with other settings: heartbeat 1 \(given 5\)"):
        study.open_queue(loaded, postgres, heartbeat=5)


def test_a_worker_cut_off_from_the_database_stops_training_and_writes_nothing(tmp_path: Path, postgres: str) -> None:
    # 40 small epochs: still training well after the cut, which comes after the first.
    group = {"task": "UR3Reach-v0", "variants": ["conther_v1"], "seeds": [4], "overrides": ["gradient_steps:10"]}
    spec = write_study(tmp_path, "pg_cut", [group], 40)
    runs = tmp_path / "runs"
    loaded = study.Study.load(spec)
    # It gives up grace - heartbeat after its last beat, and may be reaped at grace: the heartbeat is the room
    # this test has to see it stopped and not yet reaped (4 s, for a loaded machine's SIGTERM and polls).
    heartbeat, grace = 4, 12
    assert study.enqueue(loaded, study.open_queue(loaded, postgres, heartbeat=heartbeat, grace=grace))
    port = int(postgres.rsplit(":", 1)[1].split("/")[0])
    proxy = CuttableProxy(port)
    run = runs / "pg_cut" / "UR3Reach-v0" / "conther_v1" / "seed_4"
    try:
        cut_off = worker(spec, runs, postgres.replace(f":{port}/", f":{proxy.port}/"))
        wait_for(lambda: (run / "checkpoints" / "epoch_0001").is_dir() or cut_off.poll() is not None, "a first checkpoint")
        assert cut_off.poll() is None
        training = children(cut_off.pid)
        assert training
        other = worker(spec, runs, postgres)
        proxy.cut()
        cut_at = time.monotonic()
        # It gives the run up after grace - heartbeat seconds without a beat: its training process ends...
        wait_for(lambda: not any(Path(f"/proc/{pid}").exists() for pid in training), "the cut-off training to stop", 60)
        stopped_after = time.monotonic() - cut_at
        assert stopped_after < grace, stopped_after  # ...before the run can be reaped
        row = study.open_queue(loaded, postgres).rows()["UR3Reach-v0/conther_v1/seed_4"]
        assert row["state"] == "running" and row["claim"] == 1  # nobody has taken it yet
        out = other.communicate(timeout=900)[0]
        assert other.returncode == 0 and "1 runs finished" in out, out[-3000:]
    finally:
        proxy.restore()
    out_cut = cut_off.communicate(timeout=120)[0]
    proxy.close()
    assert cut_off.returncode == 0, out_cut[-3000:]
    assert re.search(r"seed_4: stopped, no beat got through to the database for \d+ s; nothing of it is written", out_cut)
    assert "finished, last-5" not in out_cut and "0 runs finished" in out_cut
    assert queue_rows(spec, postgres) == {"UR3Reach-v0/conther_v1/seed_4": ("complete", 2)}
    # The results are the second worker's run: its own rl_zoo3 folder's epochs, all of them; the cut-off
    # run's own folder stops short.
    first, second = zoo_runs(run)
    assert 1 <= len(list(csv.DictReader(open(first / "epochs.csv")))) < 40
    published = (tmp_path / "results" / "UR3Reach-v0" / "conther_v1" / "seed_4.csv").read_text()
    assert published == (second / "epochs.csv").read_text()
    assert [int(row["epoch"]) for row in csv.DictReader(published.splitlines())] == list(range(1, 41))


OLD_TABLES = """
CREATE TABLE sb3_conther_studies (name VARCHAR(200) PRIMARY KEY, heartbeat FLOAT NOT NULL, grace FLOAT NOT NULL,
    max_attempts INTEGER NOT NULL);
CREATE TABLE sb3_conther_runs (study VARCHAR(200), key VARCHAR(500), rank INTEGER NOT NULL, state VARCHAR(16) NOT NULL,
    claim INTEGER NOT NULL, attempts INTEGER NOT NULL, owner VARCHAR(200), beat_at FLOAT, value FLOAT, note TEXT,
    PRIMARY KEY (study, key));
INSERT INTO sb3_conther_studies VALUES ('pg_old', 60.0, 300.0, 6);
INSERT INTO sb3_conther_runs VALUES ('pg_old', 'UR3Reach-v0/conther_v1/seed_0', 0, 'waiting', 0, 0, NULL, NULL, NULL, NULL);
GRANT SELECT, INSERT, UPDATE ON sb3_conther_studies, sb3_conther_runs TO worker;
"""


def test_a_queue_of_an_earlier_version_is_brought_up_to_date_by_its_owner_at_once(tmp_path: Path, postgres: str) -> None:
    import sqlalchemy as sa

    from sb3_conther.experiments.run_queue import RunQueue

    server = sa.create_engine(postgres, isolation_level="AUTOCOMMIT")
    with server.connect() as connection:  # a database of its own: the other tests' tables stay as they are
        connection.execute(sa.text("DROP DATABASE IF EXISTS old_queue"))
        connection.execute(sa.text("CREATE DATABASE old_queue"))
        if not connection.execute(sa.text("SELECT 1 FROM pg_roles WHERE rolname = 'worker'")).first():
            connection.execute(sa.text("CREATE ROLE worker LOGIN"))
    server.dispose()
    owner_url = postgres.rsplit("/", 1)[0] + "/old_queue"
    worker_url = owner_url.replace("postgres@", "worker@", 1)
    owner = sa.create_engine(owner_url)
    with owner.begin() as connection:  # the tables as 0.4.0's first queue made them, the worker no owner of them
        for statement in OLD_TABLES.split(";"):
            if statement.strip():
                connection.execute(sa.text(statement))
    owner.dispose()
    # A worker that may not add the column is refused, saying what to do; nothing of the queue changes.
    with pytest.raises(RuntimeError, match=r"lacks column epochs.*ALTER TABLE sb3_conther_runs ADD COLUMN epochs INTEGER"):
        RunQueue(worker_url, "pg_old")
    assert RunQueue.peek(worker_url, "pg_old")["UR3Reach-v0/conther_v1/seed_0"]["state"] == "waiting"
    # Opened by the owner, several at once, the column is added once and the run is kept.
    with ThreadPoolExecutor(4) as pool:  # each open's error, if any, comes back with its result
        assert all(queue.heartbeat == 60.0 for queue in pool.map(lambda _: RunQueue(owner_url, "pg_old"), range(4)))
    queue = RunQueue(worker_url, "pg_old")
    claim = queue.claim("w:1")
    assert claim is not None and queue.beat(claim, 3)
    assert queue.rows()["UR3Reach-v0/conther_v1/seed_0"]["epochs"] == 3
