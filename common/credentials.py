"""Per-user private files: the mesh's secret and what is derived from it.

Every process the operator starts authenticates to the Zenoh mesh with a secret only this user can read, so
another local user's process (or a stray peer on the network) cannot join it and command the vehicle. The file is
created on first use, atomically, and never overwritten: two processes starting together end up with the same
secret, the one that won the exclusive create.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

APP_DIR = "omnirace"
SECRET_NAME = "mesh-secret"
SECRET_BYTES = 32
_PRIVATE_FILE = 0o600
_PRIVATE_DIR = 0o700
_GROUP_OTHER = stat.S_IRWXG | stat.S_IRWXO


class CredentialsError(ValueError):
    """A private file that is missing, unreadable or readable by other users; the message says which and how to fix it."""


def _config_path() -> Path:
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / APP_DIR


def config_dir() -> Path:
    """This user's omnirace configuration directory, created 0700 if missing."""
    path = _config_path()
    path.mkdir(mode=_PRIVATE_DIR, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid == os.getuid() and st.st_mode & _GROUP_OTHER:
        path.chmod(_PRIVATE_DIR)  # made by hand or by an older tool: the secret's directory is private
    return path


def default_secret_file() -> Path:
    """Where the mesh secret lives unless a process is told otherwise (the directory is not created here)."""
    return _config_path() / SECRET_NAME


def _written_aside(path: Path, content: str) -> Path:
    """`content` in a new private file next to `path`, complete on disk, for linking or renaming into place."""
    path.parent.mkdir(mode=_PRIVATE_DIR, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, _PRIVATE_FILE)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(content)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def create_private(path: Path, content: str) -> bool:
    """Create `path` with `content`, readable by this user only; False (and nothing written) if it exists.

    The content is written aside and hard-linked into place, so a reader never sees a half-written file and the
    exclusive link decides a race: the loser keeps the winner's content.
    """
    tmp = _written_aside(path, content)
    try:
        os.link(tmp, path)  # fails if `path` exists: never overwrites
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)
    return True


def replace_private(path: Path, content: str) -> None:
    """Write `path` (readable by this user only) in one step: a reader sees the old content or the new, never half."""
    tmp = _written_aside(path, content)
    try:
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_private(path: Path) -> str:
    """The content of a private file; refuses one that is missing or that group or other users can access."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise CredentialsError(f"{path}: no such file") from None
    except OSError as e:
        raise CredentialsError(f"{path}: cannot read it ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise CredentialsError(f"{path}: not a regular file")
    if st.st_mode & _GROUP_OTHER:
        raise CredentialsError(f"{path} is accessible to other users (mode {stat.S_IMODE(st.st_mode):o}): "
                               f"run `chmod 600 {path}`")
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise CredentialsError(f"{path}: cannot read it ({e.strerror})") from None


def ensure_secret(path: Path | None = None) -> str:
    """The mesh secret in `path` (default: this user's), created at random on first use."""
    path = path if path is not None else config_dir() / SECRET_NAME
    if not path.exists():  # a racing process may create it first: then its secret is read below
        create_private(path, secrets.token_hex(SECRET_BYTES) + "\n")
    secret = read_private(path).strip()
    if not secret:
        raise CredentialsError(f"{path} is empty: remove it and a new secret is created on the next start")
    if any(c.isspace() or c == ":" for c in secret):
        raise CredentialsError(f"{path}: the secret may not contain spaces or ':'")
    return secret


def dictionary_file(secret_file: Path, user: str) -> Path:
    """Where the Zenoh `user:password` dictionary derived from `secret_file` lives: next to it."""
    return secret_file.with_name(f"{secret_file.name}.{user}.users")


def ensure_dictionary(secret_file: Path, user: str, secret: str) -> Path:
    """The dictionary a peer checks incoming links against: `user` with the secret, nobody else.

    It is derived from the secret, so it is rewritten (never appended to) whenever it does not say exactly that.
    """
    path = dictionary_file(secret_file, user)
    wanted = f"{user}:{secret}\n"
    try:
        if read_private(path) == wanted:
            return path
    except CredentialsError:
        pass  # missing, or readable by others: write a fresh private one
    replace_private(path, wanted)
    return path
