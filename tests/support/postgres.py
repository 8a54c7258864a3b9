"""A real PostgreSQL server for the storage tests: a throw-away cluster, never a mock.

:func:`postgres_fixture` makes a session-scoped pytest fixture. The first test that asks for
it starts one cluster for the whole pytest run (``initdb`` + ``pg_ctl`` of the newest
``/usr/lib/postgresql/*/bin``) in a temporary directory, listening on a free loopback port
with trust authentication for the ``postgres`` superuser; it is stopped and removed when
pytest ends. As root the server runs as the ``postgres`` OS user (``runuser``), which owns
the directory; otherwise as the current user. Durability is switched off (``fsync=off``):
it is a test cluster.

:func:`database_fixture` makes the fixture most tests use: parametrized over SQLite and
PostgreSQL, the URL of a new, empty database (a file in ``tmp_path``, or a database of the
cluster dropped after the test).

Missing binaries fail the test with what to install (``.ci/run`` installs the ``postgresql``
package); they never skip it.
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import psycopg
import pytest

from support.net import free_port

_CLUSTER = pytest.StashKey["PostgresCluster"]()
_START_TIMEOUT_S = 60


def _binaries() -> Path:
    found = sorted(
        glob.glob("/usr/lib/postgresql/*/bin/initdb"),
        key=lambda path: int(Path(path).parts[-3]) if Path(path).parts[-3].isdigit() else 0,
    )
    if not found:
        pytest.fail(
            "PostgreSQL server binaries not found (/usr/lib/postgresql/*/bin/initdb): the "
            "storage tests run a real PostgreSQL server. `.ci/run` installs the `postgresql` "
            "package (apt-get install postgresql); install it and run again."
        )
    return Path(found[-1]).parent


class PostgresCluster:
    """A running throw-away PostgreSQL cluster (module docstring)."""

    def __init__(self) -> None:
        self._bin = _binaries()
        self._prefix: list[str] = []
        self.root = Path(tempfile.mkdtemp(prefix="coilpilot-pg-"))
        if os.geteuid() == 0:
            try:
                account = pwd.getpwnam("postgres")
            except KeyError:
                pytest.fail(
                    "running as root, the PostgreSQL server needs the `postgres` OS user, "
                    "which the `postgresql` package creates (.ci/run installs it)"
                )
            os.chown(self.root, account.pw_uid, account.pw_gid)
            self._prefix = ["runuser", "-u", "postgres", "--"]
        self.data = self.root / "data"
        self.port = free_port()
        self._names = itertools.count(1)
        self._started = False

    def _run(self, *args: str) -> None:
        command = [*self._prefix, *args]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            log = self.root / "server.log"
            tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            raise RuntimeError(
                f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout}\n"
                f"{done.stderr}\n{tail}"
            )

    def start(self) -> None:
        """initdb and start the server (waits until it accepts connections)."""
        self._run(
            str(self._bin / "initdb"),
            "-D",
            str(self.data),
            "-U",
            "postgres",
            "-A",
            "trust",
            "-E",
            "UTF8",
            "--no-sync",
        )
        for attempt in range(3):  # the free port may be taken before the server binds it
            options = (
                f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 "
                "-c fsync=off -c synchronous_commit=off -c full_page_writes=off"
            )
            try:
                self._run(
                    str(self._bin / "pg_ctl"),
                    "-D",
                    str(self.data),
                    "-l",
                    str(self.root / "server.log"),
                    "-o",
                    options,
                    "-w",
                    "-t",
                    str(_START_TIMEOUT_S),
                    "start",
                )
            except RuntimeError:
                if attempt == 2:
                    raise
                self.port = free_port()
            else:
                self._started = True
                return

    def stop(self) -> None:
        """Stop the server and remove its directory."""
        try:
            if self._started:
                self._run(
                    str(self._bin / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop"
                )
                self._started = False
        finally:
            shutil.rmtree(self.root, ignore_errors=True)

    def url(self, database: str) -> str:
        """The SQLAlchemy URL of ``database`` on this cluster."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def _admin(self, statement: str) -> None:
        conninfo = f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres"
        with psycopg.connect(conninfo, autocommit=True) as connection:
            connection.execute(statement.encode())

    def create_database(self) -> str:
        """A new, empty database; returns its name (:meth:`url` gives its URL)."""
        name = f"coilpilot_{next(self._names)}"
        self._admin(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        """Remove a database made by :meth:`create_database`, closing its connections."""
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def postgres_fixture() -> Callable[[pytest.FixtureRequest], PostgresCluster]:
    """A session-scoped fixture: the run's one :class:`PostgresCluster`, started on first use.

    Use as ``postgres_cluster = postgres_fixture()`` at a test module's top level; every
    module that does shares the same cluster (kept in pytest's config stash).
    """

    @pytest.fixture(scope="session")
    def postgres_cluster(request: pytest.FixtureRequest) -> PostgresCluster:
        stash = request.config.stash
        if _CLUSTER not in stash:
            cluster = PostgresCluster()
            try:
                cluster.start()
            except BaseException:
                with contextlib.suppress(Exception):
                    cluster.stop()
                raise
            stash[_CLUSTER] = cluster
            request.config.add_cleanup(cluster.stop)
        return stash[_CLUSTER]

    return postgres_cluster


def database_fixture() -> Callable[..., Iterator[str]]:
    """A fixture parametrized over SQLite and PostgreSQL: the URL of a new, empty database.

    SQLite: a file in the test's ``tmp_path``; PostgreSQL: a database of the shared cluster
    (the module must also define ``postgres_cluster = postgres_fixture()``), dropped after
    the test. Use as ``empty_db_url = database_fixture()``.
    """

    @pytest.fixture(params=["sqlite", "postgresql"])
    def empty_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
        if request.param == "sqlite":
            yield f"sqlite:///{tmp_path / 'coilpilot.db'}"
            return
        cluster: PostgresCluster = request.getfixturevalue("postgres_cluster")
        name = cluster.create_database()
        try:
            yield cluster.url(name)
        finally:
            cluster.drop_database(name)

    return empty_db_url
