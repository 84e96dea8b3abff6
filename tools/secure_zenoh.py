"""Make a fleet's secure Zenoh network: the router's access control and its clients' configs.

Access control (ACL) in Zenoh names keys, so the rules of a fleet list its robots one by one;
this tool writes them from the fleet config, so that a fleet of any size gets the same rules::

    python -m tools.secure_zenoh router  --config config/square4.yaml [--auth usrpwd|mtls|both]
    python -m tools.secure_zenoh clients --config config/square4.yaml [--auth ...] [--dir DIR]
    python -m tools.secure_zenoh names   --config config/square4.yaml

A site of several teams on one router: repeat ``--config`` (one per team; ``--site`` names one
team the site's way). Every team identity is then ``<fleet>.<name>``, each team reaches only its
own ``fleet/<fleet>/`` keys, each daemon may read the other teams' poses that its
``site.avoid_teams`` names, and ``--site-operator NAME`` (default ``site-operator``) may send
goals and e-stops to every team (:func:`site_access_control`, docs/security.md)::

    python -m tools.secure_zenoh router --config alpha.yaml --config beta.yaml [--all-drivers NAME]

``router`` prints (or writes with ``-o``) a router config; ``config/zenoh/secure.json5`` (user and
password over TCP) and ``config/zenoh/secure-tls.json5`` (mutual TLS) are its output for
``config/square4.yaml``. ``clients`` writes one client config per identity and, for user/password,
the router's credentials file with fresh random passwords. ``names`` prints the identities (for
``tools/make_certs.sh``).

Identities (a Zenoh username and/or a certificate common name):

- ``fleetd``: the daemon. Puts ``robot/*/cmd``, ``status``, ``telemetry``; serves the ``status``
  queryable; holds the ``alive/fleetd`` token; reads everything.
- ``driver-<id>``, one per robot: puts only ``robot/<id>/{pose,wheels,obstacles,state}``; reads
  only ``robot/<id>/cmd`` and its localization key (``robot/<id>/localization``, or the robot's
  ``localization.key``) (and what everyone reads); holds ``alive/<id>``.
- ``operator`` (``--operator``, repeatable): puts ``goal``, ``confirm``, ``resume``; reads
  everything.
- ``viewer`` (``--viewer``, repeatable): reads everything, puts only ``estop``.
- ``console`` (``--console``, repeatable): the Zenoh session of an operator's console
  (``fleetd view --operator-token-file``, whose own logins say which operator acts): puts
  ``goal``, ``confirm``, ``resume`` (and ``estop``); reads everything.
- ``localizer`` (``--localizer``, repeatable): puts ``robot/*/localization`` and every robot's
  custom ``localization.key`` (external pose fixes).
- ``--all-drivers NAME`` (repeatable, none by default): one driver process for every robot
  (``fleet-driver --all``): the rights of every ``driver-<id>`` at once.

Every identity may put ``estop``, read ``status``, ``telemetry``, ``estop``, ``resume`` and the
``alive/*`` tokens. Anything else is denied (``default_permission: deny``); an unknown user, a
wrong password or a certificate from another authority cannot even open a session.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from drivers.localization import localization_key
from fleetd.config import RESERVED_ID, FleetConfig, load_config
from fleetd.errors import ConfigError, FleetError
from fleetd.runtime.keys import Keys
from fleetd.runtime.site import POSE_WILDCARD

Auth = Literal["usrpwd", "mtls", "both"]
AUTH_MODES: tuple[Auth, ...] = ("usrpwd", "mtls", "both")

DAEMON = "fleetd"
"""Identity of the daemon (``fleetd run``)."""
DRIVER_PREFIX = "driver-"
"""A driver's identity is ``driver-<robot id>``."""
SECRETS_DIR = "config/zenoh/secrets"
"""Default directory of the credentials, client configs and certificates (never committed)."""
DEFAULT_LISTEN = {"usrpwd": "tcp/127.0.0.1:7447", "mtls": "tls/127.0.0.1:7447"}
"""Default router endpoint per link kind (loopback; pass ``--listen`` for the fleet LAN)."""

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")

EGRESS = ["put", "query", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"]
"""What the router may send out to an authenticated client. Data (put, query, reply, token)
reaches a client only because of a declaration that the ingress rules allowed first (a
subscriber, a queryable, a query, a liveliness subscriber), so allowing it on the whole fleet
prefix gives nothing away. The declarations tell a client's publishers and queriers that someone
listens: Zenoh 1.x clients send a put or a query only then (write-side filtering), so without them
nobody's puts would leave their process."""


def driver_identity(robot_id: str) -> str:
    """The identity of the driver of robot ``robot_id``: ``driver-<id>``."""
    return f"{DRIVER_PREFIX}{robot_id}"


@dataclass(frozen=True)
class Roles:
    """The names of the human and auxiliary identities (the daemon and drivers are fixed).

    Args:
        operators: may put ``goal``, ``confirm``, ``resume``; read everything.
        viewers: read everything; put only ``estop``.
        localizers: may put ``robot/*/localization``.
        consoles: operators' consoles (``fleetd view --operator-token-file``): may put
            ``goal``, ``confirm``, ``resume``; read everything.
    """

    operators: tuple[str, ...] = ("operator",)
    viewers: tuple[str, ...] = ("viewer",)
    localizers: tuple[str, ...] = ("localizer",)
    consoles: tuple[str, ...] = ("console",)
    all_drivers: tuple[str, ...] = ()
    """Drivers of every robot of the fleet in one process (``fleet-driver --all`` or
    ``--robots``: one Zenoh session, so one identity): each may put, read and hold what every
    ``driver-<id>`` may. None by default."""


def _check_names(names: list[str]) -> list[str]:
    bad = [n for n in names if not _NAME.match(n)]
    if bad:
        raise ConfigError(f"identity names must match {_NAME.pattern}, got {bad}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"identity names must be unique, repeated: {dup}")
    return names


def identities(cfg: FleetConfig, roles: Roles = Roles(), prefix: str = "") -> list[str]:
    """Every identity of the fleet: the daemon, one driver per robot, then ``roles``.

    ``prefix`` goes before every name (``<team>.`` on a site, :func:`site_identities`).

    Raises:
        ConfigError: a name is empty, repeated or holds characters other than letters, digits,
            ``_``, ``.`` and ``-``.
    """
    names = [DAEMON, *(driver_identity(r) for r in cfg.robot_ids())]
    names += [*roles.operators, *roles.viewers, *roles.localizers, *roles.consoles]
    names += [*roles.all_drivers]
    return _check_names([prefix + n for n in names])


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    }


def _subject(name: str, auth: Auth) -> dict[str, Any]:
    s: dict[str, Any] = {"id": name}
    if auth in ("usrpwd", "both"):
        s["usernames"] = [name]
    if auth in ("mtls", "both"):
        s["cert_common_names"] = [name]
    return s


def access_control(
    cfg: FleetConfig, auth: Auth = "usrpwd", roles: Roles = Roles()
) -> dict[str, Any]:
    """The ``access_control`` block of the fleet's router (Zenoh 1.x schema).

    Args:
        cfg: the fleet (its name and robot ids make the keys).
        auth: how a client proves who it is: ``usrpwd`` (username), ``mtls`` (certificate common
            name), ``both`` (a subject needs the username *and* the common name).
        roles: the operator, viewer and localizer names.

    Raises:
        ConfigError: bad identity names, or an unknown ``auth``.
    """
    _check_auth(auth)
    names = identities(cfg, roles)
    rules, policies = _team_rules(cfg, roles, "")
    return _block(rules, policies, names, auth)


def _check_auth(auth: str) -> None:
    if auth not in AUTH_MODES:
        raise ConfigError(f"auth must be one of {list(AUTH_MODES)}, got {auth!r}")


def _block(
    rules: list[dict[str, Any]], policies: list[dict[str, Any]], names: list[str], auth: Auth
) -> dict[str, Any]:
    used = {r for pol in policies for r in pol["rules"]}
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for r in rules if r["id"] in used],
        "subjects": [_subject(n, auth) for n in names],
        "policies": policies,
    }


def _team_rules(
    cfg: FleetConfig, roles: Roles, pre: str
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The rules and policies of one fleet; ``pre`` prefixes every rule, policy and identity."""
    names = identities(cfg, roles, pre)
    k = Keys(cfg.fleet)
    p = k.prefix
    ids = cfg.robot_ids()
    fixes = {rid: localization_key(cfg, i, k) for i, rid in enumerate(ids)}
    # custom localization.key values need their own rules (outside the prefix: egress too)
    custom = sorted({key for rid, key in fixes.items() if key != k.localization(rid)})
    outside = [key for key in custom if not key.startswith(f"{p}/")]
    drivers_all = [pre + n for n in roles.all_drivers]
    rules = [
        _rule("everyone-puts-estop", "ingress", ["put"], [k.estop]),
        _rule(
            "everyone-reads-public",
            "ingress",
            ["declare_subscriber", "query"],
            [k.status, k.telemetry, k.estop, k.resume],
        ),
        _rule(
            "everyone-reads-presence",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [f"{p}/alive/**"],
        ),
        _rule("everyone-receives", "egress", list(EGRESS), [f"{p}/**", *outside]),
        _rule("observers-read-all", "ingress", ["declare_subscriber", "query"], [f"{p}/**"]),
        _rule(
            "daemon-puts-commands",
            "ingress",
            ["put"],
            [k.robot_wildcard("cmd"), k.status, k.telemetry],
        ),
        _rule("daemon-serves-status", "ingress", ["declare_queryable", "reply"], [k.status]),
        _rule("daemon-is-alive", "ingress", ["liveliness_token"], [k.alive(RESERVED_ID)]),
        _rule("operators-put-goals", "ingress", ["put"], [k.goal, k.confirm, k.resume]),
        _rule(
            "localizers-put-fixes",
            "ingress",
            ["put"],
            [k.robot_wildcard("localization"), *custom],
        ),
    ]
    if drivers_all:
        rules += [
            _rule(
                "all-drivers-put-robots",
                "ingress",
                ["put"],
                [
                    key
                    for rid in ids
                    for key in (k.pose(rid), k.wheels(rid), k.obstacles(rid), k.state(rid))
                ],
            ),
            _rule(
                "all-drivers-read-robots",
                "ingress",
                ["declare_subscriber", "query"],
                [key for rid in ids for key in (k.cmd(rid), fixes[rid])],
            ),
            _rule(
                "all-drivers-are-alive",
                "ingress",
                ["liveliness_token"],
                [k.alive(rid) for rid in ids],
            ),
        ]
    for rid in ids:
        d = driver_identity(rid)
        rules += [
            _rule(
                f"{d}-puts-own",
                "ingress",
                ["put"],
                [k.pose(rid), k.wheels(rid), k.obstacles(rid), k.state(rid)],
            ),
            _rule(
                f"{d}-reads-own",
                "ingress",
                ["declare_subscriber", "query"],
                [k.cmd(rid), fixes[rid]],
            ),
            _rule(f"{d}-is-alive", "ingress", ["liveliness_token"], [k.alive(rid)]),
        ]
    observers = [pre + n for n in (DAEMON, *roles.operators, *roles.viewers, *roles.consoles)]
    policies: list[dict[str, Any]] = [
        {
            "id": "everyone",
            "rules": [
                "everyone-puts-estop",
                "everyone-reads-public",
                "everyone-reads-presence",
                "everyone-receives",
            ],
            "subjects": list(names),
        },
        {"id": "observers", "rules": ["observers-read-all"], "subjects": observers},
        {
            "id": "daemon",
            "rules": ["daemon-puts-commands", "daemon-serves-status", "daemon-is-alive"],
            "subjects": [pre + DAEMON],
        },
    ]
    if roles.operators:
        policies.append(
            {
                "id": "operators",
                "rules": ["operators-put-goals"],
                "subjects": [pre + n for n in roles.operators],
            }
        )
    if roles.consoles:
        policies.append(
            {
                "id": "consoles",
                "rules": ["operators-put-goals"],
                "subjects": [pre + n for n in roles.consoles],
            }
        )
    if roles.localizers:
        policies.append(
            {
                "id": "localizers",
                "rules": ["localizers-put-fixes"],
                "subjects": [pre + n for n in roles.localizers],
            }
        )
    if drivers_all:
        policies.append(
            {
                "id": "all-drivers",
                "rules": [
                    "all-drivers-put-robots",
                    "all-drivers-read-robots",
                    "all-drivers-are-alive",
                ],
                "subjects": drivers_all,
            }
        )
    for rid in ids:
        d = driver_identity(rid)
        policies.append(
            {
                "id": d,
                "rules": [f"{d}-puts-own", f"{d}-reads-own", f"{d}-is-alive"],
                "subjects": [pre + d],
            }
        )
    if pre:
        for r in rules:
            r["id"] = pre + r["id"]
        for pol in policies:
            pol["id"] = pre + pol["id"]
            pol["rules"] = [pre + r for r in pol["rules"]]
    return rules, policies


def _tls_block(certs: str, name: str, server: bool) -> dict[str, Any]:
    d = certs.rstrip("/")
    side = "listen" if server else "connect"
    return {
        "root_ca_certificate": f"{d}/ca.pem",
        f"{side}_certificate": f"{d}/{name}.pem",
        f"{side}_private_key": f"{d}/{name}-key.pem",
        "enable_mtls": True,
        "close_link_on_expiration": True,
    }


def router_config(
    cfg: FleetConfig,
    auth: Auth = "usrpwd",
    roles: Roles = Roles(),
    *,
    listen: Sequence[str] | None = None,
    credentials: str = f"{SECRETS_DIR}/credentials.txt",
    certs: str = f"{SECRETS_DIR}/certs",
) -> dict[str, Any]:
    """A whole router config: mode, loopback listener, no scouting, authentication and ACL.

    Args:
        cfg: the fleet.
        auth: ``usrpwd`` (TCP), ``mtls`` (TLS, client certificates) or ``both`` (TLS and passwords).
        roles: operator, viewer and localizer names.
        listen: router endpoints; default ``tcp/127.0.0.1:7447`` (``usrpwd``) or
            ``tls/127.0.0.1:7447``.
        credentials: the router's ``user:password`` file (relative paths: to the working
            directory of the process).
        certs: directory of ``ca.pem``, ``router.pem``, ``router-key.pem``
            (``tools/make_certs.sh``).

    Raises:
        ConfigError: bad identity names, an unknown ``auth``, or a TCP endpoint with TLS auth.
    """
    return _router(access_control(cfg, auth, roles), auth, listen, credentials, certs)


def _router(
    acl: dict[str, Any],
    auth: Auth,
    listen: Sequence[str] | None,
    credentials: str,
    certs: str,
) -> dict[str, Any]:
    tls = auth in ("mtls", "both")
    eps = list(listen) if listen else [DEFAULT_LISTEN["mtls" if tls else "usrpwd"]]
    if tls and any(not e.startswith("tls/") for e in eps):
        raise ConfigError(f"auth {auth!r} needs tls/ endpoints only, got {eps}")
    transport: dict[str, Any] = {}
    if auth in ("usrpwd", "both"):
        transport["auth"] = {"usrpwd": {"dictionary_file": credentials}}
    if tls:
        transport["link"] = {"protocols": ["tls"], "tls": _tls_block(certs, "router", server=True)}
    return {
        "mode": "router",
        "listen": {"endpoints": eps},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": acl,
    }


# ----------------------------------------------------------------------------------- a site
SITE_OPERATOR = "site-operator"
"""Default identity of the site's operator (``--site-operator``)."""


@dataclass(frozen=True)
class SiteRoles:
    """The identities of a site that belong to no team.

    Args:
        operators: may put ``goal``, ``confirm``, ``resume`` and ``estop`` of every team, and
            read every team's keys (status, telemetry, poses, liveliness).
    """

    operators: tuple[str, ...] = (SITE_OPERATOR,)


def team_roles(roles: Roles, team: str, teams: Sequence[str]) -> Roles:
    """The roles of ``team`` on a site of ``teams``, without the team prefix.

    A name ``<team>.<name>`` (``--operator alpha.alice``) is that team's only; a plain name
    (``--operator alice``) is given to every team, as ``<team>.alice``.
    """

    def pick(names: tuple[str, ...]) -> tuple[str, ...]:
        out: list[str] = []
        for n in names:
            head, dot, tail = n.partition(".")
            if dot and head in teams:
                if head == team:
                    out.append(tail)
            else:
                out.append(n)
        return tuple(out)

    return Roles(
        operators=pick(roles.operators),
        viewers=pick(roles.viewers),
        localizers=pick(roles.localizers),
        consoles=pick(roles.consoles),
        all_drivers=pick(roles.all_drivers),
    )


def _teams(cfgs: Sequence[FleetConfig]) -> list[str]:
    teams = [c.fleet for c in cfgs]
    if not teams:
        raise ConfigError("a site needs at least one fleet config")
    dup = sorted({t for t in teams if teams.count(t) > 1})
    if dup:
        raise ConfigError(f"the teams of a site need distinct fleet names, repeated: {dup}")
    return teams


def site_identities(
    cfgs: Sequence[FleetConfig], roles: Roles = Roles(), site: SiteRoles = SiteRoles()
) -> list[str]:
    """Every identity of a site: each team's as ``<fleet>.<name>``, then the site operators.

    A team's identities are those of :func:`identities` with its roles (:func:`team_roles`).

    Raises:
        ConfigError: two teams with one fleet name, or bad or clashing identity names.
    """
    teams = _teams(cfgs)
    names: list[str] = []
    for cfg in cfgs:
        names += identities(cfg, team_roles(roles, cfg.fleet, teams), f"{cfg.fleet}.")
    return _check_names([*names, *site.operators])


def watched_poses(cfg: FleetConfig, teams: Sequence[str]) -> list[str]:
    """What the daemon of ``cfg`` subscribes to for ``site.avoid_teams`` (and nothing else).

    ``all``: ``fleet/*/robot/*/pose`` (every team, this one's too); a list: each listed team's
    ``fleet/<team>/robot/*/pose``; ``[]``: nothing.
    """
    watch = cfg.site.avoid_teams
    if watch == "all":
        return [POSE_WILDCARD]
    return [Keys(t).robot_wildcard("pose") for t in watch if t != cfg.fleet]


def site_access_control(
    cfgs: Sequence[FleetConfig],
    auth: Auth = "usrpwd",
    roles: Roles = Roles(),
    site: SiteRoles = SiteRoles(),
) -> dict[str, Any]:
    """The ``access_control`` block of a site's router: several teams, each kept to its keys.

    Each team gets the rules of :func:`access_control` for its own ``fleet/<fleet>/`` keys, its
    identities named ``<fleet>.<name>``. Across teams only two things pass:

    - each daemon may subscribe to the other teams' poses that its ``site.avoid_teams`` names
      (:func:`watched_poses`), and receive them: read only, poses only;
    - the site operators (:class:`SiteRoles`) may put every team's ``goal``, ``confirm``,
      ``resume`` and ``estop`` and read every team's keys.

    Raises:
        ConfigError: two teams with one fleet name, bad identity names, or an unknown ``auth``.
    """
    _check_auth(auth)
    teams = _teams(cfgs)
    names = site_identities(cfgs, roles, site)
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    watchers: list[str] = []
    for cfg in cfgs:
        t = cfg.fleet
        r, p = _team_rules(cfg, team_roles(roles, t, teams), f"{t}.")
        rules += r
        policies += p
        watched = watched_poses(cfg, teams)
        if watched:
            watchers += watched
            rules += [
                _rule(f"{t}.daemon-watches-teams", "ingress", ["declare_subscriber"], watched),
                _rule(f"{t}.daemon-receives-teams", "egress", ["put"], watched),
            ]
            policies.append(
                {
                    "id": f"{t}.daemon-avoids-teams",
                    "rules": [f"{t}.daemon-watches-teams", f"{t}.daemon-receives-teams"],
                    "subjects": [f"{t}.{DAEMON}"],
                }
            )
    if watchers:
        # A pose leaves a driver only once it knows someone subscribes (Zenoh 1.x write-side
        # filtering): the drivers are told of the other teams' daemons' subscriptions too, so
        # that a team whose own daemon is down still shows its robots to the others.
        drivers = [
            f"{cfg.fleet}.{n}"
            for cfg in cfgs
            for n in (
                *(driver_identity(r) for r in cfg.robot_ids()),
                *team_roles(roles, cfg.fleet, teams).all_drivers,
            )
        ]
        rules.append(
            _rule("drivers-see-watchers", "egress", ["declare_subscriber"], sorted(set(watchers)))
        )
        policies.append(
            {"id": "drivers-see-watchers", "rules": ["drivers-see-watchers"], "subjects": drivers}
        )
    if site.operators:
        ks = [Keys(t) for t in teams]
        rules += [
            _rule(
                "site-operators-put",
                "ingress",
                ["put"],
                [key for k in ks for key in (k.goal, k.confirm, k.resume, k.estop)],
            ),
            _rule(
                "site-operators-read",
                "ingress",
                ["declare_subscriber", "query"],
                [f"{k.prefix}/**" for k in ks],
            ),
            _rule(
                "site-operators-presence",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                [f"{k.prefix}/alive/**" for k in ks],
            ),
            _rule("site-operators-receive", "egress", list(EGRESS), [f"{k.prefix}/**" for k in ks]),
        ]
        policies.append(
            {
                "id": "site-operators",
                "rules": [
                    "site-operators-put",
                    "site-operators-read",
                    "site-operators-presence",
                    "site-operators-receive",
                ],
                "subjects": list(site.operators),
            }
        )
    return _block(rules, policies, names, auth)


def site_router_config(
    cfgs: Sequence[FleetConfig],
    auth: Auth = "usrpwd",
    roles: Roles = Roles(),
    site: SiteRoles = SiteRoles(),
    *,
    listen: Sequence[str] | None = None,
    credentials: str = f"{SECRETS_DIR}/credentials.txt",
    certs: str = f"{SECRETS_DIR}/certs",
) -> dict[str, Any]:
    """The router config of a site (:func:`site_access_control`), arguments as for the fleet's.

    See :func:`router_config`.

    Raises:
        ConfigError: as :func:`site_access_control`, or a TCP endpoint with TLS auth.
    """
    acl = site_access_control(cfgs, auth, roles, site)
    return _router(acl, auth, listen, credentials, certs)


def client_config(
    name: str,
    auth: Auth = "usrpwd",
    *,
    connect: Sequence[str] | None = None,
    password: str | None = None,
    certs: str = f"{SECRETS_DIR}/certs",
) -> dict[str, Any]:
    """The client config of one identity (daemon, driver, operator...).

    Args:
        name: the identity (username and/or certificate name).
        auth: as for :func:`router_config`.
        connect: router endpoints; default as :data:`DEFAULT_LISTEN`.
        password: the identity's password (``usrpwd``, ``both``).
        certs: directory of ``ca.pem``, ``<name>.pem``, ``<name>-key.pem``.

    Raises:
        ConfigError: a password is needed and missing.
    """
    tls = auth in ("mtls", "both")
    eps = list(connect) if connect else [DEFAULT_LISTEN["mtls" if tls else "usrpwd"]]
    transport: dict[str, Any] = {}
    if auth in ("usrpwd", "both"):
        if not password:
            raise ConfigError(f"identity {name!r} needs a password for auth {auth!r}")
        transport["auth"] = {"usrpwd": {"user": name, "password": password}}
    if tls:
        transport["link"] = {"tls": _tls_block(certs, name, server=False)}
    return {
        "mode": "client",
        "connect": {"endpoints": eps},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
    }


def _dump(v: Any, indent: int) -> str:
    """JSON of ``v``: objects one member a line, lists of scalars and small objects inline."""
    pad = "  " * (indent + 1)
    if isinstance(v, dict) and v:
        inline = json.dumps(v, separators=(", ", ": "))
        if all(not isinstance(x, dict | list) or not x for x in v.values()) and len(inline) < 80:
            return inline
        body = ",\n".join(f"{pad}{json.dumps(k)}: {_dump(x, indent + 1)}" for k, x in v.items())
        return "{\n" + body + "\n" + "  " * indent + "}"
    if isinstance(v, list) and any(isinstance(x, dict) for x in v):
        body = ",\n".join(pad + _dump(x, indent + 1) for x in v)
        return "[\n" + body + "\n" + "  " * indent + "]"
    return json.dumps(v, separators=(", ", ": "))


def render(conf: dict[str, Any], header: Sequence[str] = ()) -> str:
    """``conf`` as a JSON5 file: JSON, with ``//`` comment lines on top."""
    head = "".join(f"// {line}".rstrip() + "\n" for line in header)
    return head + _dump(conf, 0) + "\n"


def router_header(
    config_path: str, auth: Auth, argv: Sequence[str], site: bool = False
) -> list[str]:
    """The comment block on top of a generated router config (``site``: of several teams)."""
    how = {
        "usrpwd": "user/password authentication over TCP (one user:password a line in a file)",
        "mtls": "mutual TLS: a client shows a certificate of the fleet CA, its CN is its identity",
        "both": "mutual TLS and user/password: a client needs the certificate and the password",
    }[auth]
    what = f"the site of {config_path}" if site else f"the fleet in {config_path}"
    team = ["Each team's identities (<fleet>.<name>) reach only its own fleet/<fleet>/ keys,"]
    team += ["but its daemon reads the poses site.avoid_teams names; site operators reach all."]
    return [
        f"Secure Zenoh router of {what}: {how}.",
        "Access control: default deny; the daemon alone puts robot/*/cmd, operators and consoles",
        "alone put goal/confirm/resume, every identity may put estop, each driver puts only its",
        "own robot's keys. Generated by: python -m tools.secure_zenoh " + " ".join(argv),
        *(team if site else []),
        "Do not edit by hand: regenerate (see docs/security.md). Run the router from the",
        "repository root (relative paths are read from the working directory): fleetd router",
        "--config C with zenoh.file set to this file, or any zenoh router loading it.",
    ]


def read_credentials(path: Path) -> dict[str, str]:
    """Read a ``user:password`` file (missing file: empty).

    Raises:
        ConfigError: a line without ``:``.
    """
    if not path.exists():
        return {}
    out: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise ConfigError(f"{path}:{n}: expected user:password")
        out[user] = pw
    return out


def _write_secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def write_clients(
    cfg: FleetConfig,
    directory: Path,
    auth: Auth = "usrpwd",
    roles: Roles = Roles(),
    *,
    connect: Sequence[str] | None = None,
    certs: str | None = None,
) -> list[Path]:
    """Write ``client-<name>.json5`` per identity and, for passwords, ``credentials.txt``.

    The credentials file lists exactly ``identities(cfg, roles)``: a password already in
    ``directory/credentials.txt`` is kept, a new identity gets 32 random URL-safe characters,
    and an identity no longer named is dropped (revoked once the router restarts; its client
    config file is left for you to delete). Every file is written with mode 0600.

    Returns:
        The files written.

    Raises:
        ConfigError: bad identity names or a malformed existing credentials file.
    """
    return _write_clients(identities(cfg, roles), directory, auth, connect, certs)


def write_site_clients(
    cfgs: Sequence[FleetConfig],
    directory: Path,
    auth: Auth = "usrpwd",
    roles: Roles = Roles(),
    site: SiteRoles = SiteRoles(),
    *,
    connect: Sequence[str] | None = None,
    certs: str | None = None,
) -> list[Path]:
    """:func:`write_clients` for a site: every identity of :func:`site_identities`.

    One credentials file for the site's router, one ``client-<fleet>.<name>.json5`` per team
    identity and ``client-<site operator>.json5``.

    Raises:
        ConfigError: as :func:`site_identities`, or a malformed existing credentials file.
    """
    names = site_identities(cfgs, roles, site)
    return _write_clients(names, directory, auth, connect, certs)


def _write_clients(
    names: list[str],
    directory: Path,
    auth: Auth,
    connect: Sequence[str] | None,
    certs: str | None,
) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    certs_dir = certs if certs is not None else str(directory / "certs")
    written: list[Path] = []
    passwords: dict[str, str] = {}
    if auth in ("usrpwd", "both"):
        cred = directory / "credentials.txt"
        old = read_credentials(cred)
        # identities of this fleet and roles only: one left out is revoked (restart the router)
        passwords = {n: old.get(n) or secrets.token_urlsafe(24) for n in names}
        _write_secret(cred, "".join(f"{u}:{pw}\n" for u, pw in passwords.items()))
        written.append(cred)
    for n in names:
        conf = client_config(n, auth, connect=connect, password=passwords.get(n), certs=certs_dir)
        path = directory / f"client-{n}.json5"
        _write_secret(path, render(conf, [f"Zenoh client config of identity {n!r} ({auth})."]))
        written.append(path)
    return written


def _roles(args: argparse.Namespace) -> Roles:
    return Roles(
        operators=tuple(args.operator or Roles.operators),
        viewers=tuple(args.viewer or Roles.viewers),
        localizers=tuple(args.localizer or Roles.localizers),
        consoles=tuple(args.console or Roles.consoles),
        all_drivers=tuple(args.all_drivers or ()),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of the tool (see the module docstring); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(
        prog="python -m tools.secure_zenoh", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("router", "clients", "names"):
        sp = sub.add_parser(name)
        sp.add_argument(
            "--config",
            action="append",
            required=True,
            help="the fleet config (YAML); repeat it for each team of a site",
        )
        sp.add_argument("--operator", action="append", help="operator name (default: operator)")
        sp.add_argument("--viewer", action="append", help="viewer name (default: viewer)")
        sp.add_argument("--localizer", action="append", help="localizer name (default: localizer)")
        sp.add_argument(
            "--console",
            action="append",
            help="identity of an operator's console, fleetd view (default: console)",
        )
        sp.add_argument(
            "--all-drivers",
            action="append",
            metavar="NAME",
            help="identity of a driver process serving every robot (fleet-driver --all)",
        )
        sp.add_argument(
            "--site",
            action="store_true",
            help="name identities <fleet>.<name> even with one --config (implied by several)",
        )
        sp.add_argument(
            "--site-operator",
            action="append",
            metavar="NAME",
            help=f"site operator: goals and e-stops of every team (default: {SITE_OPERATOR})",
        )
        if name != "names":
            sp.add_argument("--auth", choices=AUTH_MODES, default="usrpwd")
            sp.add_argument("--certs", default=None, help="certificates directory")
    sub.choices["router"].add_argument("--listen", action="append", help="router endpoint")
    sub.choices["router"].add_argument(
        "--credentials", default=f"{SECRETS_DIR}/credentials.txt", help="user:password file"
    )
    sub.choices["router"].add_argument("-o", "--output", help="write here instead of stdout")
    sub.choices["clients"].add_argument("--dir", default=SECRETS_DIR, help="output directory")
    sub.choices["clients"].add_argument("--connect", action="append", help="router endpoint")
    args = ap.parse_args(argv)
    try:
        cfgs = [load_config(c) for c in args.config]
        cfg = cfgs[0]
        roles = _roles(args)
        is_site = args.site or len(cfgs) > 1
        if args.site_operator and not is_site:
            raise ConfigError("--site-operator needs a site: several --config, or --site")
        site = SiteRoles(tuple(args.site_operator or SiteRoles.operators))
        if args.cmd == "names":
            names = site_identities(cfgs, roles, site) if is_site else identities(cfg, roles)
            print(" ".join(names))
        elif args.cmd == "router":
            certs = args.certs or f"{SECRETS_DIR}/certs"
            opts: dict[str, Any] = {
                "listen": args.listen,
                "credentials": args.credentials,
                "certs": certs,
            }
            if is_site:
                conf = site_router_config(cfgs, args.auth, roles, site, **opts)
            else:
                conf = router_config(cfg, args.auth, roles, **opts)
            header = router_header(", ".join(args.config), args.auth, argv, site=is_site)
            text = render(conf, header)
            if args.output:
                Path(args.output).write_text(text)
            else:
                sys.stdout.write(text)
        else:
            where = Path(args.dir)
            if is_site:
                files = write_site_clients(
                    cfgs, where, args.auth, roles, site, connect=args.connect, certs=args.certs
                )
            else:
                files = write_clients(
                    cfg, where, args.auth, roles, connect=args.connect, certs=args.certs
                )
            for f in files:
                print(f"wrote {f}")
    except FleetError as exc:
        print(f"secure_zenoh: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
