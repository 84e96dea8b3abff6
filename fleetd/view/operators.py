"""Who may act on the console: the operator token file, login sessions, failed-login limits.

``fleetd view --operator-token-file FILE`` names the operators, one a line::

    # name:token (blank lines and lines starting with # are skipped)
    alice:Jx3c9q0s7kZpX2vQ8mTn4Lw1
    bob:Q0vT5rB8nW2yK6pF1zH9dS3a

The file must be the process's own secret (no permission for group or others, ``chmod 600``),
else the view refuses to start. A login with a token gives a session: a random id of
:data:`SESSION_ID_BYTES` bytes from :mod:`secrets`, kept only in memory, expiring
:data:`SESSION_TTL_S` after the login (a restart logs everyone out). Everything here is pure but
for reading the file: the clock is injected.
"""

from __future__ import annotations

import hmac
import re
import secrets
import stat
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fleetd.errors import ConfigError

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""An operator's name: 1 to 64 letters, digits, ``_``, ``.`` or ``-`` (it goes into logs)."""
MIN_TOKEN = 16
"""Shortest token accepted [characters] (``python -c 'import secrets;
print(secrets.token_urlsafe(24))'`` makes a 32-character one)."""
MAX_TOKEN = 256
"""Longest token accepted [characters]."""
MAX_OPERATORS = 256
"""Most operators in one file."""
MAX_FILE_BYTES = 64 * 1024
"""Largest token file read [bytes]."""
SESSION_TTL_S = 8 * 3600.0
"""A session expires this long after its login [s] (one shift)."""
SESSION_ID_BYTES = 32
"""Random bytes of a session id (256 bits; URL-safe base64 in the cookie)."""
MAX_SESSIONS = 64
"""Most live sessions; a login beyond them ends the oldest session."""
MAX_FAILED_LOGINS = 20
"""Failed logins allowed per :data:`FAILED_WINDOW_S` (all clients together); beyond, logins are
refused (HTTP 429) until the window has passed."""
FAILED_WINDOW_S = 60.0
"""Window of the failed-login limit [s]."""

Clock = Callable[[], float]


def load_operators(path: str | Path) -> dict[str, str]:
    """Read an operator token file: ``{name: token}``.

    Raises:
        ConfigError: the file is missing, unreadable, larger than :data:`MAX_FILE_BYTES`,
            accessible by group or others, holds no operator, or a line is not ``name:token``
            with a valid name and a token of :data:`MIN_TOKEN` to :data:`MAX_TOKEN` characters,
            or a name or token is repeated. The message names the file and the line, never a
            token.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ConfigError(f"operator token file {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"operator token file {p}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ConfigError(
            f"operator token file {p} is readable or writable by others (mode {mode:04o}): "
            f"it holds the operators' secrets; chmod 600 {p}"
        )
    if st.st_size > MAX_FILE_BYTES:
        raise ConfigError(f"operator token file {p}: larger than {MAX_FILE_BYTES} bytes")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"operator token file {p}: cannot read it: {exc}") from None
    return parse_operators(text, str(p))


def parse_operators(text: str, where: str = "<operators>") -> dict[str, str]:
    """Parse ``name:token`` lines (see :func:`load_operators`); ``where`` names the source.

    Raises:
        ConfigError: as :func:`load_operators`.
    """
    ops: dict[str, str] = {}
    tokens: set[str] = set()
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, token = line.partition(":")
        name, token = name.strip(), token.strip()
        if not sep or not name or not token:
            raise ConfigError(f"{where}:{n}: expected name:token")
        if not NAME.match(name):
            raise ConfigError(
                f"{where}:{n}: operator name {name[:64]!r} must match {NAME.pattern}"
            )
        if not MIN_TOKEN <= len(token) <= MAX_TOKEN:
            raise ConfigError(
                f"{where}:{n}: the token of {name!r} has {len(token)} characters; it needs "
                f"{MIN_TOKEN} to {MAX_TOKEN} (a random one: python -c 'import secrets; "
                "print(secrets.token_urlsafe(24))')"
            )
        if name in ops:
            raise ConfigError(f"{where}:{n}: operator {name!r} is named twice")
        if token in tokens:
            raise ConfigError(f"{where}:{n}: the token of {name!r} is another operator's too")
        if len(ops) >= MAX_OPERATORS:
            raise ConfigError(f"{where}:{n}: more than {MAX_OPERATORS} operators")
        ops[name] = token
        tokens.add(token)
    if not ops:
        raise ConfigError(f"{where}: no operator (one name:token a line)")
    return ops


@dataclass(frozen=True)
class Session:
    """A logged-in operator.

    Attributes:
        sid: the session id (the cookie's value).
        operator: the operator's name.
        expires: when it expires, on the sessions' clock [s].
    """

    sid: str
    operator: str
    expires: float


class Sessions:
    """Operators' tokens and their live sessions (thread-safe, bounded).

    Args:
        operators: ``{name: token}`` (:func:`load_operators`).
        clock: monotonic clock [s].
        ttl_s: session lifetime [s].
        max_sessions: most live sessions.
        max_failed: failed logins allowed per ``failed_window_s``.
        failed_window_s: window of the failed-login limit [s].
    """

    def __init__(
        self,
        operators: dict[str, str],
        clock: Clock = time.monotonic,
        ttl_s: float = SESSION_TTL_S,
        max_sessions: int = MAX_SESSIONS,
        max_failed: int = MAX_FAILED_LOGINS,
        failed_window_s: float = FAILED_WINDOW_S,
    ) -> None:
        self._tokens = [(name, tok.encode()) for name, tok in operators.items()]
        self.clock = clock
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self.max_failed = int(max_failed)
        self.failed_window_s = float(failed_window_s)
        self._live: OrderedDict[str, Session] = OrderedDict()  # oldest login first
        self._failed: deque[float] = deque(maxlen=self.max_failed)
        self._lock = threading.Lock()

    @property
    def names(self) -> list[str]:
        """The operators' names, in file order."""
        return [n for n, _ in self._tokens]

    def throttled(self) -> float:
        """Seconds until a login is accepted again (0: now) [s]."""
        now = self.clock()
        with self._lock:
            if len(self._failed) < self.max_failed:
                return 0.0
            return max(0.0, self._failed[0] + self.failed_window_s - now)

    def login(self, token: str) -> Session | None:
        """A new session for the operator whose token this is, or None (counted as failed).

        Every operator's token is compared in constant time; the caller checks
        :meth:`throttled` first.
        """
        given = token.encode("utf-8", "replace")
        who = None
        for name, tok in self._tokens:  # no early exit: the time does not tell who matched
            if hmac.compare_digest(given, tok):
                who = name
        now = self.clock()
        with self._lock:
            if who is None:
                self._failed.append(now)
                return None
            self._expire(now)
            while len(self._live) >= self.max_sessions:
                self._live.popitem(last=False)
            s = Session(secrets.token_urlsafe(SESSION_ID_BYTES), who, now + self.ttl_s)
            self._live[s.sid] = s
            return s

    def get(self, sid: str | None) -> Session | None:
        """The live session of this id, or None (unknown, ended or expired)."""
        if not sid:
            return None
        now = self.clock()
        with self._lock:
            s = self._live.get(sid)
            if s is None:
                return None
            if s.expires <= now:
                del self._live[sid]
                return None
            return s

    def logout(self, sid: str | None) -> Session | None:
        """End a session; returns it (None: there was none)."""
        if not sid:
            return None
        with self._lock:
            return self._live.pop(sid, None)

    def count(self) -> int:
        """Live sessions now."""
        with self._lock:
            self._expire(self.clock())
            return len(self._live)

    def _expire(self, now: float) -> None:
        for sid in [k for k, s in self._live.items() if s.expires <= now]:
            del self._live[sid]


__all__ = [
    "MAX_SESSIONS",
    "SESSION_TTL_S",
    "Session",
    "Sessions",
    "load_operators",
    "parse_operators",
]
