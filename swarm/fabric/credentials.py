"""Per-run credentials: one user name and password per role, readable by their owner only.

Layout of a credentials folder (created with mode 0700; every file mode 0600)::

    <creds_dir>/<role>.json    {"schema": 1, "run": ..., "role": ..., "user": ..., "password": ...}
    <creds_dir>/usrpwd.txt     the router's dictionary: one "user:password" line per role of the run

One file per role, so that on several hosts each machine is given only the file of the role it runs.
A role's file, once written, is kept: a restarted router or process finds the same password.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from swarm.fabric.keyspace import validate_run_name

CREDENTIALS_SCHEMA = 1
DICTIONARY_NAME = "usrpwd.txt"


@dataclass(frozen=True)
class Credentials:
    run: str
    role: str
    user: str
    password: str


def role_file(creds_dir: Path, role: str) -> Path:
    """Where the credentials of ``role`` are kept."""
    return Path(creds_dir) / f"{role}.json"


def dictionary_file(creds_dir: Path) -> Path:
    """The router's user/password dictionary."""
    return Path(creds_dir) / DICTIONARY_NAME


def _write_private(path: Path, text: str) -> Path:
    """Write a mode-0600 temporary file next to ``path``, whatever the umask; return its path."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    return tmp


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"{path} is readable by others (mode {stat.filemode(mode)}); run: chmod 600 {path}")


def load_credentials(creds_dir: Path, role: str, run: str) -> Credentials:
    """Read the credentials of ``role`` for ``run``; raises FileNotFoundError or ValueError."""
    path = role_file(creds_dir, role)
    _check_private(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        creds = Credentials(run=data["run"], role=data["role"], user=data["user"], password=data["password"])
        schema = data["schema"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a credentials file: {exc}") from None
    if schema != CREDENTIALS_SCHEMA or creds.role != role:
        raise ValueError(f"{path} holds schema {schema!r} for role {creds.role!r}, expected {role!r}")
    if creds.run != run:
        raise ValueError(f"{path} belongs to run {creds.run!r}, not {run!r}")
    return creds


def _create_credentials(creds_dir: Path, role: str, run: str) -> Credentials:
    """Generate and publish a role's file; if another process published it first, keep that one."""
    creds = Credentials(run=run, role=role, user=role, password=secrets.token_urlsafe(24))
    document = {"schema": CREDENTIALS_SCHEMA, "run": run, "role": role, "user": creds.user, "password": creds.password}
    tmp = _write_private(role_file(creds_dir, role), json.dumps(document, indent=2) + "\n")
    try:
        # link() refuses an existing name, so two processes creating the same role cannot both win.
        os.link(tmp, role_file(creds_dir, role))
    except FileExistsError:
        return load_credentials(creds_dir, role, run)
    finally:
        tmp.unlink()
    return creds


def ensure_credentials(creds_dir: Path, run: str, roles: Iterable[str]) -> dict[str, Credentials]:
    """Load or create the credentials of every role of ``run``, and (re)write the router's dictionary.

    The dictionary lists exactly ``roles``: a role file left from a run with more roles no longer opens.
    """
    validate_run_name(run)
    creds_dir = Path(creds_dir)
    creds_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    found: dict[str, Credentials] = {}
    for role in roles:
        try:
            found[role] = load_credentials(creds_dir, role, run)
        except FileNotFoundError:
            found[role] = _create_credentials(creds_dir, role, run)
    lines = "".join(f"{creds.user}:{creds.password}\n" for creds in found.values())
    os.replace(_write_private(dictionary_file(creds_dir), lines), dictionary_file(creds_dir))
    return found
