"""Admin and operator tokens: where the admin token comes from, hashing and comparison, and
which operator sockets are open on which token (so a re-issued link ends the old one's)."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

logger = logging.getLogger(__name__)

ADMIN_TOKEN_FILE_NAME = "admin_token"
TOKEN_BYTES = 32


@dataclass(frozen=True)
class AdminToken:
    """The admin token and where it came from.

    Attributes:
        token: The raw bearer token.
        source: ``"env"`` when taken from ``RISO_ADMIN_TOKEN``, ``"file"`` when read from the
            data directory, ``"generated"`` when created (and saved) on this start.
        path: The token file for ``"file"`` and ``"generated"``, else ``None``.
    """

    token: str
    source: Literal["env", "file", "generated"]
    path: Path | None

    def describe_source(self) -> str:
        """Returns a line for the console saying where the token is, never the token itself."""
        if self.source == "env":
            return "admin token: from RISO_ADMIN_TOKEN"
        verb = "generated and saved in" if self.source == "generated" else "read from"
        return f"admin token: {verb} {self.path}"


def resolve_admin_token(*, env_token: str | None, data_dir: Path) -> AdminToken:
    """Finds the admin token: the environment first, then the data directory, else a new one.

    A generated token is written to ``data_dir/admin_token`` with mode 0600, created exclusively
    so that two servers starting together cannot end up with different tokens.

    Args:
        env_token: Value of ``RISO_ADMIN_TOKEN`` (``Settings.admin_token``), or ``None``.
        data_dir: The data directory; created if missing.

    Returns:
        The token with its source.

    Raises:
        ValueError: If the token file exists but is empty.
        OSError: If the data directory or the token file cannot be created or read.
    """
    if env_token:
        return AdminToken(token=env_token, source="env", path=None)
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / ADMIN_TOKEN_FILE_NAME
    token = secrets.token_urlsafe(TOKEN_BYTES)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_token_file(path)
    with os.fdopen(fd, "w", encoding="utf-8") as file:
        file.write(token + "\n")
    logger.info("generated a new admin token in %s", path)
    return AdminToken(token=token, source="generated", path=path)


def _read_token_file(path: Path) -> AdminToken:
    existing = path.read_text(encoding="utf-8").strip()
    if not existing:
        raise ValueError(f"admin token file {path} is empty; delete it to generate a new one")
    if path.stat().st_mode & 0o077:
        logger.warning("admin token file %s is readable by other users; chmod 600 it", path)
    return AdminToken(token=existing, source="file", path=path)


def new_token() -> str:
    """Returns a fresh random URL-safe token (e.g. a run's operator token)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def hash_token(token: str) -> str:
    """Returns the SHA-256 hex digest of a token, as stored in the database.

    A plain hash (no salt or stretching) is enough because tokens are 256-bit random values,
    not passwords a person chose.
    """
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def tokens_equal(given: str | None, expected: str) -> bool:
    """Compares two tokens in constant time; ``None`` (no token sent) never matches."""
    if given is None:
        return False
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


#: A newer console link was issued for the run (as HTTP 410 Gone: this link is over for good).
#: Closes the old link's operator socket and its 3D-view sockets alike.
CLOSE_LINK_REPLACED = 4410
LINK_REPLACED_REASON = "this link was replaced"


@dataclass
class OpenLink:
    """One socket of an operator link (its console's, or its 3D view's), by the token it opened
    with (see :class:`OpenLinks`).

    Attributes:
        token_hash: the operator token's hash.
        console_id: the loop's console of the socket, once it has one.
        wake: called (from any thread) when the link is replaced: wakes the socket's closer.
        replaced: set when the run's link was re-issued; the socket then applies nothing more.
    """

    token_hash: str
    console_id: int | None = None
    wake: Callable[[], None] | None = None
    replaced: bool = False


class OpenLinks:
    """The operator sockets open now, by token, so that re-issuing a run's console link ends
    the old link's sockets at once rather than leaving them driving the arm.

    A socket registers *before* its token is checked: a link re-issued between the check and
    the registration would otherwise miss it. Either the check sees the new token (and refuses),
    or :meth:`replace` sees the registration.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open: dict[int, OpenLink] = {}

    def open(self, token_hash: str) -> OpenLink:
        link = OpenLink(token_hash)
        with self._lock:
            self._open[id(link)] = link
        return link

    def attach(self, link: OpenLink, console_id: int | None, wake: Callable[[], None]) -> bool:
        """Give the link its console (None for a 3D-view socket, which drives nothing) and its
        closer; False when it was replaced meanwhile."""
        with self._lock:
            link.console_id = console_id
            link.wake = wake
            return not link.replaced

    def close(self, link: OpenLink) -> None:
        with self._lock:
            self._open.pop(id(link), None)

    def replace(self, old_token_hash: str) -> list[OpenLink]:
        """Mark every socket of the old token replaced; the ones to close and wake."""
        with self._lock:
            hit = [link for link in self._open.values() if link.token_hash == old_token_hash]
            for link in hit:
                link.replaced = True
            return hit
