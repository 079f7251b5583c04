"""
The queue of a study's runs: one row per run in a SQL database, claimed and kept alive by atomic updates.

Any SQLAlchemy URL works: ``sqlite:///runs/studies/<study>/study.db`` on one machine, or
``postgresql://user@host/db`` (the ``cluster`` extra brings the psycopg driver) for several. Every
rule that keeps a run from being lost or trained twice is one atomic statement, never a read then a write:

- **Enqueue.** A row is inserted under its primary key (study, run key) or not at all: each run is queued once.
- **Claim.** A worker moves the first waiting row in the study's order to ``running`` while its claim
  counter still has the value it read; the new value is the worker's token. Of two workers that read
  the same row, one update matches and the other takes the next row.
- **Beat.** A beat updates the row only while the token is still the worker's. A beat that matches
  nothing, or ``grace - heartbeat`` seconds without one getting through, makes the worker stop the
  training before anyone else may have claimed the run.
- **Reap.** A running row whose last beat is older than the grace period goes back to ``waiting``
  (``failed`` after ``max_attempts`` claims), in its place in the study's order.
- **Complete.** Only the token holder's update marks a run complete (and matches again for it, should
  the reply be lost); only after it matches does the worker move the run's results, staged under its
  token beside them before the update, into place, so they are written once. Staged results of a
  complete run whose worker died before moving them come in when a worker next looks for a run.

Times are the database server's clock, so machines whose clocks differ agree on what is stale. The
heartbeat and grace are stored with the study when it is first opened; opening it with others is refused.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

METADATA = sa.MetaData()
STUDIES = sa.Table(
    "sb3_conther_studies",
    METADATA,
    sa.Column("name", sa.String(200), primary_key=True),
    sa.Column("heartbeat", sa.Float, nullable=False),
    sa.Column("grace", sa.Float, nullable=False),
    sa.Column("max_attempts", sa.Integer, nullable=False),
)
RUNS = sa.Table(
    "sb3_conther_runs",
    METADATA,
    sa.Column("study", sa.String(200), primary_key=True),
    sa.Column("key", sa.String(500), primary_key=True),
    sa.Column("rank", sa.Integer, nullable=False),
    #: waiting, running, complete or failed
    sa.Column("state", sa.String(16), nullable=False),
    #: Incremented by every claim: the value after a claim is its holder's token.
    sa.Column("claim", sa.Integer, nullable=False),
    sa.Column("attempts", sa.Integer, nullable=False),
    sa.Column("owner", sa.String(200)),
    sa.Column("beat_at", sa.Float),
    sa.Column("value", sa.Float),
    sa.Column("note", sa.Text),
    #: The epochs its holder had finished at its last beat (``status`` shows them on every machine).
    sa.Column("epochs", sa.Integer),
)
DEFAULT_HEARTBEAT, DEFAULT_GRACE_BEATS, DEFAULT_MAX_ATTEMPTS = 60.0, 5, 6
CONNECT_ARGS: dict[str, dict[str, Any]] = {"sqlite": {"timeout": 60}, "postgresql": {"connect_timeout": 10}}
#: The database server's clock in seconds since the epoch, per dialect.
SERVER_CLOCKS = {"postgresql": "extract(epoch from clock_timestamp())", "sqlite": "((julianday('now') - 2440587.5) * 86400.0)"}


def _clock() -> float:
    """Seconds that also run while the machine is suspended (a suspended worker must find its deadline passed)."""
    return time.clock_gettime(time.CLOCK_BOOTTIME) if hasattr(time, "CLOCK_BOOTTIME") else time.monotonic()


def worker_name() -> str:
    """``host:pid``: who holds a run, as ``status`` shows it."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class Claim:
    """A run held by this worker: its key and the token its beats and completion must match."""

    key: str
    token: int


class RunQueue:
    """
    One study's runs on a SQL database (the module docstring has the rules).

    :param url: SQLAlchemy URL of the database.
    :param study: The study's name (several studies can share a database).
    :param heartbeat: Seconds between a worker's beats; None: the stored value (60 for a new study).
    :param grace: Seconds without a beat before a run goes to another worker, at least two heartbeats;
        None: the stored value (5 heartbeats for a new study).
    :param max_attempts: Claims of one run before it is failed, not queued again; None: the stored value.
    """

    def __init__(
        self, url: str, study: str, heartbeat: float | None = None, grace: float | None = None, max_attempts: int | None = None
    ) -> None:
        # sqlite: wait for the other writers' locks; PostgreSQL: give up a connection attempt after 10 s.
        connect_args = CONNECT_ARGS.get(url.split(":", 1)[0].split("+", 1)[0], {})
        try:
            self.engine = sa.create_engine(url, connect_args=connect_args, pool_pre_ping=True)
        except ModuleNotFoundError as error:
            raise ModuleNotFoundError(
                f"{error}: the database driver for {url.split(':', 1)[0]}:// is not installed; for PostgreSQL, "
                "pip install 'sb3-conther[cluster]' (psycopg 3, which SQLAlchemy picks for postgresql://)"
            ) from error
        self.study = study
        self._create_tables()
        self.heartbeat, self.grace, self.max_attempts = self._settings(heartbeat, grace, max_attempts)

    def _create_tables(self) -> None:
        for attempt in range(5):  # two processes creating the tables at once: one of them loses and retries
            try:
                METADATA.create_all(self.engine, checkfirst=True)
                self._add_new_columns()
                return
            except (IntegrityError, ProgrammingError, OperationalError):
                if attempt == 4:
                    raise
                time.sleep(0.2 * (attempt + 1))

    def _add_new_columns(self) -> None:
        """Add the columns a queue made by an earlier version lacks (``epochs``); its rows are kept."""
        for table in (STUDIES, RUNS):
            present = {column["name"] for column in sa.inspect(self.engine).get_columns(table.name)}
            for column in table.columns:
                if column.name in present:
                    continue
                kind = column.type.compile(dialect=self.engine.dialect)
                try:  # nullable, so every existing row takes NULL
                    with self.engine.begin() as connection:
                        connection.execute(sa.text(f"ALTER TABLE {table.name} ADD COLUMN {column.name} {kind}"))
                except (ProgrammingError, OperationalError) as error:
                    if column.name in {found["name"] for found in sa.inspect(self.engine).get_columns(table.name)}:
                        continue  # another process added it first
                    if "permission" in str(error).lower() or "owner" in str(error).lower():
                        raise RuntimeError(
                            f"the queue's table {table.name} was made by an earlier version and lacks column "
                            f"{column.name}, which this database user may not add: open the study once as the "
                            f"table's owner, or run ALTER TABLE {table.name} ADD COLUMN {column.name} {kind} as it"
                        ) from error
                    raise

    def _settings(self, heartbeat: float | None, grace: float | None, max_attempts: int | None) -> tuple[float, float, int]:
        beat = DEFAULT_HEARTBEAT if heartbeat is None else float(heartbeat)
        wanted = {
            "heartbeat": beat,
            "grace": DEFAULT_GRACE_BEATS * beat if grace is None else float(grace),
            "max_attempts": DEFAULT_MAX_ATTEMPTS if max_attempts is None else int(max_attempts),
        }
        if wanted["grace"] < 2 * wanted["heartbeat"]:
            raise ValueError(
                f"grace ({wanted['grace']:g} s) must be at least two heartbeats ({wanted['heartbeat']:g} s each): a "
                "worker gives its run up after grace - heartbeat seconds without a beat; raise --grace"
            )
        self._insert_once(STUDIES, {"name": self.study, **wanted})
        with self.engine.connect() as connection:
            stored = connection.execute(sa.select(STUDIES).where(STUDIES.c.name == self.study)).mappings().one()
        given = {"heartbeat": heartbeat, "grace": grace, "max_attempts": max_attempts}
        differ = [
            f"{name} {stored[name]:g} (given {value:g})"
            for name, value in given.items()
            if value is not None and float(value) != stored[name]
        ]
        if differ:
            raise ValueError(
                f"study {self.study} on this storage was started with other settings: {', '.join(differ)}. Every worker "
                "must beat and wait alike; leave --heartbeat and --grace out to use the stored ones."
            )
        return float(stored["heartbeat"]), float(stored["grace"]), int(stored["max_attempts"])

    def _insert_once(self, table: sa.Table, row: dict[str, Any]) -> bool:
        """Insert ``row`` unless its primary key is there; whether it was inserted. One atomic statement."""
        dialect = self.engine.dialect.name
        if dialect in ("postgresql", "sqlite"):
            insert = postgresql.insert(table) if dialect == "postgresql" else sqlite.insert(table)
            # RETURNING tells whether a row went in (psycopg reports no rowcount for ON CONFLICT DO NOTHING).
            statement = insert.values(**row).on_conflict_do_nothing().returning(*table.primary_key.columns)
            with self.engine.begin() as connection:
                return connection.execute(statement).first() is not None
        try:  # any other database: the primary key refuses the second insert
            with self.engine.begin() as connection:
                connection.execute(table.insert().values(**row))
            return True
        except IntegrityError:
            return False

    def _now(self) -> Any:
        """The database server's clock, in seconds since the epoch (an SQL expression); this machine's elsewhere."""
        clock = SERVER_CLOCKS.get(self.engine.dialect.name)
        return sa.literal_column(clock, sa.Float) if clock else sa.literal(time.time(), sa.Float)

    def _this_study(self) -> Any:
        return RUNS.c.study == self.study

    def enqueue(self, keys: Sequence[str], ranks: dict[str, int]) -> list[str]:
        """
        Queue each run of ``keys`` that has no row yet, and queue again those that failed; return them.

        :param keys: Run keys, in the study's order.
        :param ranks: Each run's place in the study's order (claims go by it).
        """
        added = []
        for key in keys:
            row = {"study": self.study, "key": key, "rank": ranks[key], "state": "waiting", "claim": 0, "attempts": 0}
            if self._insert_once(RUNS, row):
                added.append(key)
                continue
            with self.engine.begin() as connection:  # a failed run is queued again, atomically
                again = sa.update(RUNS).where(self._this_study(), RUNS.c.key == key, RUNS.c.state == "failed")
                if connection.execute(again.values(state="waiting", attempts=0, owner=None, note=None)).rowcount:
                    added.append(key)
        return added

    def claim(self, owner: str, keys: Sequence[str] | None = None) -> Claim | None:
        """
        Take the first waiting run in the study's order (of ``keys``, if given); None when none waits.

        :param owner: Who takes it (``host:pid``).
        :param keys: Only these runs (a worker's ``--only``).
        """
        while True:
            query = sa.select(RUNS.c.key, RUNS.c.claim).where(self._this_study(), RUNS.c.state == "waiting")
            if keys is not None:
                query = query.where(RUNS.c.key.in_(list(keys)))
            with self.engine.connect() as connection:
                row = connection.execute(query.order_by(RUNS.c.rank, RUNS.c.key).limit(1)).first()
            if row is None:
                return None
            take = sa.update(RUNS).where(
                self._this_study(), RUNS.c.key == row.key, RUNS.c.state == "waiting", RUNS.c.claim == row.claim
            )
            values = dict(state="running", claim=row.claim + 1, attempts=RUNS.c.attempts + 1, owner=owner, note=None)
            # No epochs until its first beat: the new holder may start again from epoch 0 on another machine.
            values.update(beat_at=self._now(), epochs=None)
            with self.engine.begin() as connection:
                if connection.execute(take.values(**values)).rowcount == 1:
                    return Claim(row.key, row.claim + 1)
            # another worker took it between the read and the update: try the next one

    def _update_held(self, claim: Claim, **values: Any) -> bool:
        """Set ``values`` in the run's row if ``claim`` still holds it; whether it did. One atomic statement."""
        held = (RUNS.c.key == claim.key, RUNS.c.claim == claim.token, RUNS.c.state == "running")
        with self.engine.begin() as connection:
            return connection.execute(sa.update(RUNS).where(self._this_study(), *held).values(**values)).rowcount == 1

    def beat(self, claim: Claim, epochs: int | None = None) -> bool:
        """Record that the holder of ``claim`` is alive (and its ``epochs`` done, if given); False if it lost the run."""
        return self._update_held(claim, beat_at=self._now(), **({} if epochs is None else {"epochs": epochs}))

    def complete(self, claim: Claim, value: float) -> bool:
        """
        Mark the run complete if ``claim`` still holds it; whether it did (only then may its results be written).

        True again for the claim that completed it: a retry after the reply to a committed update was lost.
        """
        done = (RUNS.c.key == claim.key, RUNS.c.claim == claim.token, RUNS.c.state.in_(("running", "complete")))
        with self.engine.begin() as connection:
            update = sa.update(RUNS).where(self._this_study(), *done).values(state="complete", value=value, owner=None)
            return connection.execute(update).rowcount == 1

    def fail(self, claim: Claim, note: str) -> bool:
        """Mark the run failed (not queued again until ``enqueue``) if ``claim`` still holds it."""
        return self._update_held(claim, state="failed", note=note[-2000:], owner=None)

    def release(self, claim: Claim) -> bool:
        """
        Give the run back to its place in the queue, if ``claim`` still holds it (its worker was stopped).

        The claim does not count as an attempt, and the next worker takes the run at once, without
        waiting for the grace period to pass.
        """
        return self._update_held(
            claim, state="waiting", owner=None, attempts=RUNS.c.attempts - 1, note="given back by its stopped worker"
        )

    def reap(self) -> int:
        """Queue again (or fail, past ``max_attempts``) every run whose holder stopped beating; how many."""
        stale = sa.update(RUNS).where(self._this_study(), RUNS.c.state == "running", RUNS.c.beat_at < self._now() - self.grace)
        state = sa.case((RUNS.c.attempts >= self.max_attempts, "failed"), else_="waiting")
        note = sa.literal("its worker stopped beating: ") + sa.func.coalesce(RUNS.c.owner, "")
        with self.engine.begin() as connection:
            return int(connection.execute(stale.values(state=state, owner=None, note=note)).rowcount)

    @staticmethod
    def peek(url: str, study: str) -> dict[str, dict[str, Any]]:
        """Every run's row, by key, without creating anything (``status`` before any ``run`` stores no settings)."""
        engine = sa.create_engine(url)
        try:
            return _rows(engine, study) if sa.inspect(engine).has_table(RUNS.name) else {}
        finally:
            engine.dispose()

    def rows(self) -> dict[str, dict[str, Any]]:
        """Every run's row, by key."""
        return _rows(self.engine, self.study)

    def count(self, *states: str, keys: Sequence[str] | None = None) -> int:
        """How many runs (of ``keys``, if given) are in one of ``states``."""
        query = sa.select(sa.func.count()).select_from(RUNS).where(self._this_study(), RUNS.c.state.in_(states))
        if keys is not None:
            query = query.where(RUNS.c.key.in_(list(keys)))
        with self.engine.connect() as connection:
            return int(connection.execute(query).scalar_one())


def _rows(engine: sa.Engine, study: str) -> dict[str, dict[str, Any]]:
    # Only the columns there: peek() reads a queue an earlier version made without adding any.
    present = {column["name"] for column in sa.inspect(engine).get_columns(RUNS.name)}
    columns = [column for column in RUNS.columns if column.name in present]
    with engine.connect() as connection:
        rows = connection.execute(sa.select(*columns).where(RUNS.c.study == study)).mappings().all()
    return {row["key"]: dict(row) for row in rows}


class Heartbeat:
    """
    Beats for a claim in a thread; ``lost()`` says, at any time, whether the holder must give the run up.

    Lost: a beat matched nothing (the run was reaped), or none got through for ``grace - heartbeat``
    seconds, so the training stops before others may reap the run. ``lost()`` checks the deadline
    itself, so a beat hanging on an unreachable database does not delay it.
    """

    def __init__(self, queue: RunQueue, claim: Claim, progress: Callable[[], int] | None = None) -> None:
        """:param progress: The run's epochs done so far, sent with each beat."""
        self.queue, self.claim, self.progress = queue, claim, progress
        self.last_ok = _clock()
        self._taken: str | None = None
        self._done = threading.Event()
        threading.Thread(target=self._loop, name=f"beat {claim.key}", daemon=True).start()

    def _loop(self) -> None:
        # Twice per heartbeat, so that one slow beat does not bring the deadline (grace - heartbeat) near.
        while not self._done.wait(self.queue.heartbeat / 2):
            try:
                epochs = self.progress() if self.progress is not None else None
            except Exception:  # a run folder caught mid-write: beat without the epochs this time
                epochs = None
            try:
                beaten = self.queue.beat(self.claim, epochs)
            except Exception:  # the database cannot be reached: lost() tells when it has been too long
                continue
            if not beaten:
                if not self._done.is_set():  # stopped: the run may have been completed meanwhile, not taken
                    self._taken = "its claim was taken (reaped after a gap in its beats)"
                return
            self.last_ok = _clock()

    def lost(self) -> str | None:
        """Why the run must be given up, or None while it is still this worker's."""
        silent = _clock() - self.last_ok
        if self._taken is None and silent >= self.queue.grace - self.queue.heartbeat:
            return f"no beat got through to the database for {silent:.0f} s"
        return self._taken

    def stop(self) -> None:
        self._done.set()
