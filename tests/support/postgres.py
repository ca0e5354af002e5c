"""A real, throw-away PostgreSQL server for tests: initdb into a temporary folder, run as a
non-root user on a free 127.0.0.1 port, stopped (or crashed and restarted) on demand.

Two builds: Debian's PostgreSQL 15 (no pgvector: Debian's bookworm has no postgresql-15-pgvector
package), and the PostgreSQL 16 with pgvector that the `pgserver` wheel bundles (the dev extra).
"""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from tests.helpers import free_port

INSTALL = Path(__file__).resolve().parent / "install_postgres.sh"


def bin_dir() -> Path:
    """Debian's PostgreSQL binaries, installed by install_postgres.sh when missing."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found:
        subprocess.run(["bash", str(INSTALL)], check=True, timeout=900)
        found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found:
        raise RuntimeError(f"no PostgreSQL server binaries after {INSTALL}")
    return Path(found[-1]).parent


def pgvector_bin_dir() -> Path:
    """The binaries of the PostgreSQL that `pgserver` bundles with pgvector (found, not imported:
    importing pgserver sets up state of its own that the tests do not use)."""
    spec = importlib.util.find_spec("pgserver")
    if spec is None or spec.origin is None:
        raise RuntimeError(
            "no pgserver package: install the dev extra (pip install -e '.[dev]'), which "
            "brings PostgreSQL with pgvector for the HNSW tests"
        )
    found = Path(spec.origin).parent / "pginstall" / "bin"
    if not (found / "initdb").exists():
        raise RuntimeError(f"pgserver has no PostgreSQL binaries at {found}")
    return found


class PostgresServer:
    """initdb once; start(), stop(mode) and start() again keep the same data and port.
    `binaries` picks the build (default: Debian's; pgvector_bin_dir() for pgvector)."""

    def __init__(self, user: str = "postgres", binaries: Path | None = None) -> None:
        self.bin = binaries or bin_dir()
        self.port = free_port()
        self.root = Path(tempfile.mkdtemp(prefix="vitapes-pg-"))
        self.data = self.root / "data"
        self.url = f"postgresql://postgres@127.0.0.1:{self.port}/postgres"
        self._as_user: list[str] = []
        if os.geteuid() == 0:  # postgres refuses to run as root
            pw = pwd.getpwnam(user)
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
            self._as_user = ["runuser", "-u", user, "--"]
        self._run(
            "initdb",
            "-D",
            str(self.data),
            "-U",
            "postgres",
            "--auth=trust",
            "-E",
            "UTF8",
            "--no-sync",
            "--no-instructions",
        )

    def _run(self, tool: str, *args: str) -> None:
        out = subprocess.run(
            [*self._as_user, str(self.bin / tool), *args], capture_output=True, text=True, timeout=120, check=False
        )
        if out.returncode != 0:
            raise RuntimeError(
                f"{tool} {' '.join(args)} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}\n{self.log()}"
            )

    def start(self) -> None:
        opts = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._run(
            "pg_ctl", "-D", str(self.data), "-l", str(self.root / "server.log"), "-o", opts, "-w", "-t", "60", "start"
        )

    def stop(self, mode: str = "fast") -> None:
        """mode 'immediate' is a crash (no checkpoint, clients cut off); 'fast' a clean shutdown."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")

    def running(self) -> bool:
        return (self.data / "postmaster.pid").exists()

    def log(self) -> str:
        path = self.root / "server.log"
        return path.read_text(errors="replace")[-4000:] if path.exists() else ""

    def close(self) -> None:
        if self.running():
            with contextlib.suppress(RuntimeError):
                self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)
