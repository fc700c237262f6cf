"""Gallery test fixtures: a throwaway PostgreSQL cluster, a fresh database per test, and both stores as one parameter.

The cluster is a real server (`scripts/postgres_cluster.py`): ``initdb`` in a temporary folder,
``pg_ctl start`` listening on a unix socket in that folder only (no TCP port, so it cannot clash
with another server), stopped and deleted at the end of the session. As root, the server runs as
the ``postgres`` user (``initdb`` refuses root). With ``FACESCAN_TEST_POSTGRES`` set to a DSN (a role that may create
databases), that server is used instead. The tests fail, not skip, when PostgreSQL is absent.

Import the fixtures into a test module: ``from gallery_fixtures import gallery_location, ...``.
"""

from __future__ import annotations

import importlib.util
import os
import urllib.parse
import uuid
from pathlib import Path

import pytest

ENV_DSN = "FACESCAN_TEST_POSTGRES"
ROOT = Path(__file__).resolve().parents[1]


def _cluster_module():
    """scripts/postgres_cluster.py (the throwaway cluster), loaded by path: scripts/ is not a package."""
    spec = importlib.util.spec_from_file_location("postgres_cluster", ROOT / "scripts" / "postgres_cluster.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def with_database(dsn: str, database: str) -> str:
    """`dsn` pointed at another database of the same server."""
    parts = urllib.parse.urlsplit(dsn)
    return urllib.parse.urlunsplit(parts._replace(path="/" + database))


def with_role(dsn: str, role: str) -> str:
    """`dsn` logging in as another role (no password: the test cluster trusts its own socket)."""
    parts = urllib.parse.urlsplit(dsn)
    host = parts.netloc.split("@", 1)[-1]
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{role}@{host}"))


def admin_execute(dsn: str, *statements: str, params=None):
    import psycopg
    with psycopg.connect(dsn, autocommit=True) as connection:
        result = None
        for statement in statements:
            result = connection.execute(statement, params)
        return result.fetchall() if result is not None and result.description else None


@pytest.fixture(scope="session")
def postgres_server():
    """The DSN of a PostgreSQL server's maintenance database, as a role that may create databases and roles."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.fail("the PostgreSQL gallery tests need psycopg: pip install 'psycopg[binary]'")
    if os.environ.get(ENV_DSN):
        yield os.environ[ENV_DSN]
        return
    clusters = _cluster_module()
    try:
        cluster = clusters.ThrowawayCluster()
        dsn = cluster.start()
    except clusters.ClusterError as error:
        pytest.fail(f"{error} (or set {ENV_DSN} to a server's DSN)")
    try:
        yield dsn
    finally:
        cluster.stop()


@pytest.fixture
def postgres_url(postgres_server):
    """A fresh, empty database on the test server (dropped afterwards): where a gallery is created."""
    name = f"gallery_{uuid.uuid4().hex[:12]}"
    admin_execute(postgres_server, f'CREATE DATABASE "{name}"')
    yield with_database(postgres_server, name)
    admin_execute(postgres_server, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", "postgresql"])
def gallery_location(request, tmp_path):
    """Where a new gallery goes, once per store: an SQLite file path, then a PostgreSQL database URL."""
    if request.param == "sqlite":
        return tmp_path / "g.sqlite"
    return request.getfixturevalue("postgres_url")


def is_postgres(location) -> bool:
    return isinstance(location, str) and location.startswith("postgresql://")


def gallery_rows(location) -> dict:
    """Every row of every gallery table, for comparing a gallery before and after (both stores)."""
    tables = ("facescan_gallery", "subjects", "signatures", "crops", "audit")
    if is_postgres(location):
        import psycopg
        with psycopg.connect(location, autocommit=True) as connection:
            return {t: sorted(map(repr, connection.execute(f"SELECT * FROM facescan.{t}").fetchall())) for t in tables}
    import sqlite3
    connection = sqlite3.connect(f"file:{urllib.parse.quote(str(Path(location).absolute()))}?mode=ro", uri=True)
    try:
        return {t: sorted(map(repr, connection.execute(f"SELECT * FROM {t}").fetchall())) for t in tables}
    finally:
        connection.close()


def execute_raw(location, statement: str, params=()):
    """Run one statement directly on a gallery's tables (to damage or inspect it as an outsider would)."""
    if is_postgres(location):
        import psycopg
        with psycopg.connect(location, autocommit=True) as connection:
            connection.execute("SET search_path = facescan")
            result = connection.execute(statement.replace("?", "%s"), params)
            return result.fetchall() if result.description else None
    import sqlite3
    connection = sqlite3.connect(Path(location))
    try:
        rows = connection.execute(statement, params).fetchall()
        connection.commit()
        return rows
    finally:
        connection.close()


def new_role(server_dsn: str, role: str) -> None:
    admin_execute(server_dsn, f'DROP ROLE IF EXISTS "{role}"', f'CREATE ROLE "{role}" LOGIN')


def unique_role(prefix: str = "station") -> str:
    return f"{prefix}_{uuid.uuid4().hex[:8]}"
