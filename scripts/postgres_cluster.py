"""A throwaway PostgreSQL cluster in a temporary folder, on a unix socket there only: for tests and benchmarks.

    python3 scripts/postgres_cluster.py start [--port P]   # prints the folder and the DSN
    python3 scripts/postgres_cluster.py stop FOLDER

``initdb`` makes the cluster (trust authentication: only the socket in the 0700 folder
reaches it), ``pg_ctl`` starts it with no TCP listener, so it cannot clash with another
server. As root the server runs as the ``postgres`` user (``initdb`` refuses root). The
server programs are found on PATH or in Debian's ``/usr/lib/postgresql/VERSION/bin``.
"""

from __future__ import annotations

import argparse
import glob
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
import urllib.parse
from pathlib import Path

ADMIN_ROLE = "facescan_admin"
SERVER_USER = "postgres"  # the Debian package's user, which runs the cluster when called as root


class ClusterError(RuntimeError):
    """PostgreSQL is missing or the cluster could not start."""


def postgres_bin(program: str) -> str:
    """Path of a PostgreSQL server program."""
    found = shutil.which(program)
    if found:
        return found
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{program}"),
                        key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
    if not candidates:
        raise ClusterError(f"PostgreSQL is not installed ({program} not found): install Debian's postgresql "
                           "(scripts/install.sh does)")
    return candidates[-1]


class ThrowawayCluster:
    """A PostgreSQL cluster in a temporary folder, reachable only through its unix socket there."""

    def __init__(self, folder: str | Path | None = None, *, port: int = 5432, fsync: bool = False):
        self.folder = Path(folder) if folder else Path(tempfile.mkdtemp(prefix="facescan-pg-"))
        self.data = self.folder / "data"
        self.log = self.folder / "server.log"
        self.port = int(port)  # names the socket file only: the server opens no TCP port
        self.fsync = fsync
        self._as_user: list[str] = []
        if os.geteuid() == 0:
            try:
                account = pwd.getpwnam(SERVER_USER)
            except KeyError:
                raise ClusterError(f"as root, the cluster needs the '{SERVER_USER}' user that Debian's postgresql "
                                   "package creates: install it (scripts/install.sh does)") from None
            os.chown(self.folder, account.pw_uid, account.pw_gid)
            self._as_user = ["runuser", "-u", SERVER_USER, "--"]

    def _run(self, *command: str) -> None:
        result = subprocess.run([*self._as_user, *command], capture_output=True, text=True, timeout=120)
        if result.returncode != 0:
            log = self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""
            raise ClusterError(f"{Path(command[0]).name} failed ({result.returncode}): "
                               f"{result.stderr.strip()[-2000:]}\n{log}")

    def start(self) -> str:
        """Create and start the cluster; returns the DSN of its maintenance database as the admin role."""
        self._run(postgres_bin("initdb"), "-D", str(self.data), "-U", ADMIN_ROLE, "--auth=trust", "--no-sync",
                  "-E", "UTF8", "--locale=C.UTF-8")
        options = (f"-k {self.folder} -c listen_addresses='' -p {self.port} -c max_connections=60 "
                   f"-c fsync={'on' if self.fsync else 'off'}")
        self._run(postgres_bin("pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-o", options, "-w",
                  "-t", "60", "start")
        return self.dsn("postgres")

    def dsn(self, database: str, role: str = ADMIN_ROLE) -> str:
        return f"postgresql://{role}@/{database}?host={urllib.parse.quote(str(self.folder))}&port={self.port}"

    def stop(self) -> None:
        """Stop the server and delete the folder."""
        if (self.data / "postmaster.pid").exists():
            subprocess.run([*self._as_user, postgres_bin("pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w",
                            "stop"], capture_output=True, timeout=60)
        shutil.rmtree(self.folder, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    start = sub.add_parser("start")
    start.add_argument("--port", type=int, default=5432)
    stop = sub.add_parser("stop")
    stop.add_argument("folder")
    args = parser.parse_args(argv)
    try:
        if args.command == "start":
            cluster = ThrowawayCluster(port=args.port)
            print(cluster.folder)
            print(cluster.start())
        else:
            ThrowawayCluster(args.folder).stop()
    except ClusterError as error:
        print(f"postgres_cluster: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
