"""The console's operators: the token file, login sessions, the failed-login limit."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fleetd.errors import ConfigError
from fleetd.view.operators import MAX_SESSIONS, Sessions, load_operators, parse_operators

ALICE, BOB = "alice-token-0123456789", "bob-token-9876543210xy"


class Clock:
    """A settable clock [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _file(tmp_path: Path, text: str, mode: int = 0o600) -> Path:
    p = tmp_path / "operators.txt"
    p.write_text(text)
    os.chmod(p, mode)
    return p


def test_a_token_file_of_the_owner_alone_is_read_in_order(tmp_path: Path) -> None:
    """``name:token`` lines, comments and blank lines skipped, file order kept."""
    p = _file(tmp_path, f"# operators\n\nalice:{ALICE}\n  bob : {BOB}  \n")
    assert load_operators(p) == {"alice": ALICE, "bob": BOB}
    assert list(load_operators(p)) == ["alice", "bob"]


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_token_file_others_may_read_or_write_is_refused_with_the_fix(
    tmp_path: Path, mode: int
) -> None:
    """Group or world permissions: a ConfigError naming the file, its mode and chmod 600."""
    p = _file(tmp_path, f"alice:{ALICE}\n", mode)
    with pytest.raises(ConfigError) as err:
        load_operators(p)
    text = str(err.value)
    assert str(p) in text and f"{mode:04o}" in text and "chmod 600" in text
    assert ALICE not in text


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("", "no operator"),
        ("# only a comment\n", "no operator"),
        ("alice\n", ":1: expected name:token"),
        (f"ali ce:{ALICE}\n", ":1: operator name"),
        ("alice:short\n", "needs 16 to 256"),
        (f"alice:{ALICE}\nalice:{BOB}\n", ":2: operator 'alice' is named twice"),
        (f"alice:{ALICE}\nbob:{ALICE}\n", ":2: the token of 'bob' is another operator's"),
    ],
)
def test_malformed_token_files_name_the_line_and_never_a_token(text: str, why: str) -> None:
    """Each bad line is a ConfigError with the source, the line number and the reason."""
    with pytest.raises(ConfigError) as err:
        parse_operators(text, "ops.txt")
    assert why in str(err.value) and str(err.value).startswith("ops.txt")
    assert ALICE not in str(err.value) and BOB not in str(err.value)


def test_a_missing_token_file_is_a_config_error(tmp_path: Path) -> None:
    """A path that does not exist: ConfigError naming it (exit 2 in the CLI)."""
    with pytest.raises(ConfigError, match="operator token file"):
        load_operators(tmp_path / "none.txt")


def test_login_gives_a_random_session_that_expires() -> None:
    """The right token: a session of that operator, a fresh 43-char id each time, expiring."""
    clock = Clock()
    s = Sessions({"alice": ALICE, "bob": BOB}, clock=clock, ttl_s=60.0)
    a1, a2, b = s.login(ALICE), s.login(ALICE), s.login(BOB)
    assert a1 and a2 and b
    assert (a1.operator, b.operator) == ("alice", "bob")
    assert len({a1.sid, a2.sid, b.sid}) == 3 and min(len(x.sid) for x in (a1, a2, b)) >= 43
    assert s.get(a1.sid) == a1 and s.get(b.sid) == b
    assert s.get("forged") is None and s.get(None) is None
    clock.t += 59.0
    assert s.get(a1.sid) == a1
    clock.t += 2.0
    assert s.get(a1.sid) is None and s.count() == 0


def test_wrong_tokens_give_nothing_and_are_limited() -> None:
    """A wrong token is None; after max_failed in the window logins wait, then work again."""
    clock = Clock()
    s = Sessions({"alice": ALICE}, clock=clock, max_failed=3, failed_window_s=60.0)
    for bad in ("", ALICE[:-1], ALICE + "x"):
        assert s.login(bad) is None
    assert s.throttled() == pytest.approx(60.0)
    clock.t += 30.0
    assert s.throttled() == pytest.approx(30.0)
    clock.t += 31.0
    assert s.throttled() == 0.0 and s.login(ALICE) is not None


def test_logout_ends_the_session_and_the_table_stays_bounded() -> None:
    """Logout ends exactly that session; beyond MAX_SESSIONS the oldest login is dropped."""
    s = Sessions({"alice": ALICE}, clock=Clock())
    first = s.login(ALICE)
    assert first is not None
    later = [s.login(ALICE) for _ in range(MAX_SESSIONS)]
    assert s.count() == MAX_SESSIONS
    assert s.get(first.sid) is None  # the oldest went
    last = later[-1]
    assert last is not None and s.logout(last.sid) == last
    assert s.get(last.sid) is None and s.logout(last.sid) is None
    assert s.count() == MAX_SESSIONS - 1
