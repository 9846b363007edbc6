"""The DuckDB file and who may write it: the connection the queue and the results share.

**Who writes.** DuckDB lets one process open a file read-write, and that process locks every
other one out, readers too. So exactly one process, the service (or ``sanex run`` for its own
file), opens the catalog; worker processes never do. They hand finished episodes back to it as
Arrow tables. Inside the process, writes are serialised by one lock and every thread reads
through its own cursor; every write is one transaction, committed whole or not at all.
"""

from __future__ import annotations

import datetime as dt
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import duckdb

SCHEMA = (Path(__file__).with_name("schema.sql")).read_text()


def first(rows: list[tuple]) -> tuple | None:
    # DuckDB 2 keeps a half-fetched result open on the connection: always fetch all.
    return rows[0] if rows else None


def now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UnopenableDatabase(Exception):
    """A file that is there but that DuckDB cannot open as its database: corrupt, of another format
    or of a newer DuckDB, or held by another process. Its message is one line: the file and why."""


class Database:
    @staticmethod
    def check_openable(path: str | Path) -> None:
        """Raise ``UnopenableDatabase`` if ``path`` exists but cannot be opened as a DuckDB database.
        The file is attached read-only as DuckDB's own format with no extension to load (DuckDB
        would otherwise fetch one to read, say, a SQLite file), so it is left as it is; a file not
        there yet passes (opening it creates it)."""
        if not Path(path).exists():
            return
        probe = duckdb.connect(config={"autoload_known_extensions": False, "autoinstall_known_extensions": False})
        try:
            probe.execute("ATTACH ? AS probe (READ_ONLY, TYPE DUCKDB)", [str(path)])
        except duckdb.Error as exc:
            raise UnopenableDatabase(f"cannot open the catalog {path}: {' '.join(str(exc).split())}") from None
        finally:
            probe.close()

    def __init__(self, path: str | Path, *, read_only: bool = False, memory_limit: str | None = None) -> None:
        """``memory_limit`` caps DuckDB's buffer pool (a size such as "1GiB"; None: DuckDB's default)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        config = {"memory_limit": memory_limit} if memory_limit is not None else {}
        self._con = duckdb.connect(str(self.path), read_only=read_only, config=config)
        self._write = threading.Lock()
        self._local = threading.local()
        if not read_only:
            self._con.execute(SCHEMA)

    def _cursor(self) -> duckdb.DuckDBPyConnection:
        cursor = getattr(self._local, "cursor", None)
        if cursor is None:
            cursor = self._local.cursor = self._con.cursor()
        return cursor

    @contextmanager
    def _transaction(self) -> Iterator[duckdb.DuckDBPyConnection]:
        with self._write:
            cur = self._cursor()
            cur.execute("BEGIN TRANSACTION")
            try:
                yield cur
                cur.execute("COMMIT")
            except BaseException:
                try:
                    cur.execute("ROLLBACK")
                except duckdb.Error:
                    pass  # a failed COMMIT has already rolled back
                raise

    def close(self) -> None:
        self._con.close()

    def memory_limit(self) -> str:
        """DuckDB's buffer-pool cap on this connection, as DuckDB prints it."""
        return self._cursor().execute("SELECT current_setting('memory_limit')").fetchall()[0][0]
