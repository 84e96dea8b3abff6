"""The commands' shared options and ``[HOST:]PORT``, in the leaf every command may import."""

from __future__ import annotations

import argparse

import pytest

from fleetd.args import (
    SUBCOMMANDS,
    add_connect,
    add_foxglove,
    add_foxglove_operator,
    add_zenoh_config,
    parse_hostport,
)
from fleetd.errors import ConfigError


@pytest.mark.parametrize(("text", "want"), [
    ("8765", ("127.0.0.1", 8765)),
    ("0.0.0.0:9000", ("0.0.0.0", 9000)),
    ("[::1]:0", ("::1", 0)),
    (":80", ("127.0.0.1", 80)),
])
def test_hostport_defaults_to_loopback(text: str, want: tuple[str, int]) -> None:
    """``PORT`` or ``HOST:PORT``; no host means 127.0.0.1; port 0 asks for a free one."""
    assert parse_hostport(text) == want


@pytest.mark.parametrize("text", ["", "x", "host:", "70000", "-1", "1.5"])
def test_a_bad_hostport_names_what_is_wrong(text: str) -> None:
    """Not a port in 0..65535: a ConfigError that quotes the input or the range."""
    with pytest.raises(ConfigError, match=r"PORT|0\.\.65535"):
        parse_hostport(text)


def test_the_builders_add_their_options() -> None:
    """Each builder adds its option, with the documented spelling and repeatability."""
    p = argparse.ArgumentParser()
    for add in (add_foxglove, add_foxglove_operator, add_connect, add_zenoh_config):
        add(p)
    a = p.parse_args(["--foxglove", "8765", "--foxglove-operator", "--connect", "tcp/a:1",
                      "--connect", "tcp/b:2", "--zenoh-config", "c.json5"])
    assert (a.foxglove, a.foxglove_operator, a.connect, a.zenoh_config) == (
        "8765", True, ["tcp/a:1", "tcp/b:2"], "c.json5")


def test_the_table_names_every_command_in_help_order() -> None:
    """``fleetd run | router | demo | sim | plot | view``, each a ``module:add_parser``."""
    assert [n for n, _ in SUBCOMMANDS] == ["run", "router", "demo", "sim", "plot", "view"]
    assert all(":" in target for _, target in SUBCOMMANDS)
    assert dict(SUBCOMMANDS)["demo"] == "fleetd.demo:add_parser"
