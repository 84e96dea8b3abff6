"""The secure-Zenoh generator (tools/secure_zenoh.py) and tools/make_certs.sh."""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
from pathlib import Path

import pytest
import yaml

from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.errors import ConfigError
from tests.conftest import ROOT, SQUARE4
from tools import secure_zenoh as sz

PENTAGON6 = ROOT / "config" / "pentagon6.yaml"
MAKE_CERTS = ROOT / "tools" / "make_certs.sh"


def test_identities_are_the_daemon_each_driver_and_the_roles() -> None:
    """One identity per robot, named after its id, plus the daemon and the four roles."""
    cfg = load_config(PENTAGON6)
    names = sz.identities(cfg)
    assert names[0] == "fleetd"
    assert names[1 : 1 + len(cfg.robots)] == [f"driver-{r}" for r in cfg.robot_ids()]
    assert names[1 + len(cfg.robots) :] == ["operator", "viewer", "localizer", "console"]


@pytest.mark.parametrize(
    "roles",
    [
        sz.Roles(operators=("fleetd",)),
        sz.Roles(viewers=("driver-r1",)),
        sz.Roles(operators=("alice", "alice")),
        sz.Roles(operators=("bad name",)),
        sz.Roles(localizers=("",)),
    ],
)
def test_clashing_or_malformed_identity_names_are_refused(roles: sz.Roles) -> None:
    """A role named like another identity, twice, empty or with a space is a ConfigError."""
    with pytest.raises(ConfigError):
        sz.access_control(load_config(SQUARE4), "usrpwd", roles)


def test_every_robot_gets_its_own_rules_and_no_subject_is_anyone() -> None:
    """Each driver may put only its own robot's keys; every subject names someone."""
    cfg = load_config(PENTAGON6)
    acl = sz.access_control(cfg, "both", sz.Roles(operators=("alice", "bob")))
    rules = {r["id"]: r for r in acl["rules"]}
    for rid in cfg.robot_ids():
        own = rules[f"driver-{rid}-puts-own"]["key_exprs"]
        assert own == [
            f"fleet/{cfg.fleet}/robot/{rid}/{leaf}"
            for leaf in ("pose", "wheels", "obstacles", "state")
        ]
    for s in acl["subjects"]:
        assert s["usernames"] == [s["id"]] and s["cert_common_names"] == [s["id"]]
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["operators"]["subjects"] == ["alice", "bob"]
    assert "driver-" not in " ".join(pol["observers"]["subjects"])
    # every rule a policy names exists, and every rule is used
    assert {r for p in acl["policies"] for r in p["rules"]} == set(rules)


def test_tls_router_refuses_a_tcp_endpoint() -> None:
    """A TLS router with a tcp/ listener would take clients without certificates: refused."""
    with pytest.raises(ConfigError):
        sz.router_config(load_config(SQUARE4), "mtls", listen=["tcp/127.0.0.1:7447"])
    with pytest.raises(ConfigError):
        sz.access_control(load_config(SQUARE4), "kerberos")  # type: ignore[arg-type]


def test_write_clients_keeps_passwords_and_writes_private_files(tmp_path: Path) -> None:
    """Re-running keeps passwords, adds random distinct ones, drops the unnamed; files are 0600."""
    cfg = load_config(SQUARE4)
    files = sz.write_clients(cfg, tmp_path, "usrpwd")
    first = sz.read_credentials(tmp_path / "credentials.txt")
    assert set(first) == set(sz.identities(cfg))
    assert len(set(first.values())) == len(first) and min(map(len, first.values())) >= 32
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
    sz.write_clients(cfg, tmp_path, "usrpwd", sz.Roles(operators=("operator", "alice")))
    second = sz.read_credentials(tmp_path / "credentials.txt")
    assert {k: second[k] for k in first} == first and "alice" in second
    sz.write_clients(cfg, tmp_path, "usrpwd", sz.Roles(viewers=()))  # alice, viewer: revoked
    third = sz.read_credentials(tmp_path / "credentials.txt")
    assert set(third) == set(first) - {"viewer"} and third["fleetd"] == first["fleetd"]
    client = json.loads(
        "\n".join(
            ln
            for ln in (tmp_path / "client-alice.json5").read_text().splitlines()
            if not ln.startswith("//")
        )
    )
    assert client["transport"]["auth"]["usrpwd"] == {"user": "alice", "password": second["alice"]}


def test_main_writes_the_router_config_and_fails_cleanly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``router -o`` writes the generated config; a bad fleet config exits 2 with a message."""
    out = tmp_path / "r.json5"
    assert sz.main(["router", "--config", str(SQUARE4), "--auth", "both", "-o", str(out)]) == 0
    text = "\n".join(ln for ln in out.read_text().splitlines() if not ln.startswith("//"))
    assert json.loads(text) == sz.router_config(load_config(SQUARE4), "both")
    assert sz.main(["names", "--config", str(SQUARE4)]) == 0
    assert capsys.readouterr().out.split() == sz.identities(load_config(SQUARE4))
    bad = tmp_path / "bad.yaml"
    bad.write_text("fleet: demo\n")
    assert sz.main(["router", "--config", str(bad)]) == 2
    assert "secure_zenoh:" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_make_certs_names_each_certificate_after_its_identity(tmp_path: Path) -> None:
    """Each certificate's CN is its name, signed by the CA; keys are private; bad names fail."""
    d = tmp_path / "certs"
    subprocess.run(
        ["bash", str(MAKE_CERTS), "-d", str(d), "-s", "IP:10.0.0.2", "driver-r1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    subj = subprocess.run(
        ["openssl", "x509", "-in", str(d / "driver-r1.pem"), "-noout", "-subject"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "CN = driver-r1" in subj or "CN=driver-r1" in subj
    ok = subprocess.run(
        [
            "openssl",
            "verify",
            "-CAfile",
            str(d / "ca.pem"),
            str(d / "driver-r1.pem"),
            str(d / "router.pem"),
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    san = subprocess.run(
        ["openssl", "x509", "-in", str(d / "router.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "127.0.0.1" in san and "10.0.0.2" in san
    for key in d.glob("*-key.pem"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
    before = (d / "ca.pem").read_bytes()
    subprocess.run(
        ["bash", str(MAKE_CERTS), "-d", str(d), "operator"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    assert (d / "ca.pem").read_bytes() == before, "the CA was made again"
    bad = subprocess.run(["bash", str(MAKE_CERTS), "-d", str(d), "bad/name"], capture_output=True)
    assert bad.returncode != 0 and not (d / "bad").exists()


def _team(name: str, **over: object) -> FleetConfig:
    data = yaml.safe_load(SQUARE4.read_text())
    data.update({"fleet": name, **over})
    return parse_config(data)


def test_site_identities_are_named_per_team_and_roles_can_belong_to_one_team() -> None:
    """On a site every team identity is ``<fleet>.<name>``; ``--operator alpha.x`` is alpha's."""
    cfgs = [_team("alpha"), _team("beta")]
    roles = sz.Roles(operators=("alpha.alice", "bob"), all_drivers=("drivers",))
    names = sz.site_identities(cfgs, roles, sz.SiteRoles(("boss",)))
    assert names[:2] == ["alpha.fleetd", "alpha.driver-r1"]
    assert {"alpha.alice", "alpha.bob", "beta.bob", "alpha.drivers", "beta.drivers"} <= set(names)
    assert "beta.alice" not in names and names[-1] == "boss"
    with pytest.raises(ConfigError):  # two teams, one fleet name
        sz.site_identities([_team("alpha"), _team("alpha")])
    with pytest.raises(ConfigError):  # a site operator named like a team identity
        sz.site_identities(cfgs, sz.Roles(), sz.SiteRoles(("alpha.fleetd",)))


def test_site_rules_keep_each_team_to_its_keys_and_let_daemons_read_only_poses() -> None:
    """Every team rule names its own prefix only; the cross-team rules are poses or the site's."""
    cfgs = [_team("alpha"), _team("beta", site={"avoid_teams": ["alpha", "gamma"]})]
    acl = sz.site_access_control(cfgs, "usrpwd", sz.Roles(all_drivers=("drivers",)))
    rules = {r["id"]: r for r in acl["rules"]}
    for rid, rule in rules.items():
        team = rid.partition(".")[0]
        if rid.endswith("-teams"):  # a daemon's read of the other teams' poses
            assert rule["messages"] in (["declare_subscriber"], ["put"]), rid
            assert all(k.endswith("/robot/*/pose") for k in rule["key_exprs"]), rid
        elif team in ("alpha", "beta"):
            assert all(k.startswith(f"fleet/{team}/") for k in rule["key_exprs"]), rid
    assert rules["alpha.daemon-watches-teams"]["key_exprs"] == ["fleet/*/robot/*/pose"]
    assert rules["beta.daemon-watches-teams"]["key_exprs"] == [
        "fleet/alpha/robot/*/pose",
        "fleet/gamma/robot/*/pose",
    ]
    assert rules["site-operators-put"]["key_exprs"] == [
        f"fleet/{t}/{leaf}"
        for t in ("alpha", "beta")
        for leaf in ("goal", "confirm", "resume", "estop")
    ]
    assert "fleet/beta/robot/r4/state" in rules["beta.all-drivers-put-robots"]["key_exprs"]
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["alpha.daemon-avoids-teams"]["subjects"] == ["alpha.fleetd"]
    assert pol["site-operators"]["subjects"] == ["site-operator"]
    assert {r for p in acl["policies"] for r in p["rules"]} == set(rules)
    assert [s["id"] for s in acl["subjects"]] == sz.site_identities(
        cfgs, sz.Roles(all_drivers=("drivers",))
    )
    off = sz.site_access_control([_team("alpha", site={"avoid_teams": []}), _team("beta")])
    assert "alpha.daemon-watches-teams" not in {r["id"] for r in off["rules"]}


def test_main_makes_a_site_from_several_configs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--config`` twice: the site's router config, names and client files.

    ``--site-operator`` without a site is refused.
    """
    paths = []
    for t in ("alpha", "beta"):
        p = tmp_path / f"{t}.yaml"
        p.write_text(SQUARE4.read_text().replace("fleet: demo", f"fleet: {t}"))
        paths.append(p)
    two = ["--config", str(paths[0]), "--config", str(paths[1])]
    out = tmp_path / "site.json5"
    assert sz.main(["router", *two, "--site-operator", "boss", "-o", str(out)]) == 0
    text = "\n".join(ln for ln in out.read_text().splitlines() if not ln.startswith("//"))
    cfgs = [load_config(p) for p in paths]
    assert json.loads(text) == sz.site_router_config(cfgs, site=sz.SiteRoles(("boss",)))
    assert sz.main(["names", *two]) == 0
    assert capsys.readouterr().out.split() == sz.site_identities(cfgs)
    assert sz.main(["clients", *two, "--dir", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / "client-beta.driver-r2.json5").exists()
    assert set(sz.read_credentials(tmp_path / "s" / "credentials.txt")) == set(
        sz.site_identities(cfgs)
    )
    capsys.readouterr()
    assert sz.main(["names", "--config", str(paths[0]), "--site"]) == 0
    assert capsys.readouterr().out.split()[0] == "alpha.fleetd"
    assert sz.main(["names", "--config", str(paths[0]), "--site-operator", "boss"]) == 2


def test_all_drivers_identity_has_every_drivers_rights_in_one_fleet() -> None:
    """``--all-drivers drivers``: one identity that puts, reads and holds what each driver may."""
    cfg = load_config(SQUARE4)
    acl = sz.access_control(cfg, "usrpwd", sz.Roles(all_drivers=("drivers",)))
    rules = {r["id"]: r for r in acl["rules"]}
    per_robot = [rules[f"driver-{rid}-{what}"] for rid in cfg.robot_ids() for what in ("puts-own",)]
    assert rules["all-drivers-put-robots"]["key_exprs"] == [
        k for r in per_robot for k in r["key_exprs"]
    ]
    assert rules["all-drivers-are-alive"]["key_exprs"] == [
        f"fleet/demo/alive/{rid}" for rid in cfg.robot_ids()
    ]
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["all-drivers"]["subjects"] == ["drivers"]
    assert "drivers" in pol["everyone"]["subjects"] and "drivers" in sz.identities(
        cfg, sz.Roles(all_drivers=("drivers",))
    )
    assert "drivers" not in sz.identities(cfg)  # none by default


def test_a_console_may_put_goals_and_read_everything_but_command_nothing() -> None:
    """The console identity (fleetd view's session): goal/confirm/resume and reads; no cmd."""
    cfg = load_config(SQUARE4)
    acl = sz.access_control(cfg, "usrpwd", sz.Roles(consoles=("page", "wall-screen")))
    rules = {r["id"]: r for r in acl["rules"]}
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["consoles"]["subjects"] == ["page", "wall-screen"]
    assert pol["consoles"]["rules"] == ["operators-put-goals"]
    assert rules["operators-put-goals"]["key_exprs"] == [
        "fleet/demo/goal", "fleet/demo/confirm", "fleet/demo/resume"
    ]
    assert {"page", "wall-screen"} <= set(pol["observers"]["subjects"])
    held = {p["id"] for p in acl["policies"] if "page" in p["subjects"]}
    assert held == {"everyone", "observers", "consoles"}  # no cmd, no pose, no token
    assert "console" in sz.identities(cfg) and "console" not in sz.identities(
        cfg, sz.Roles(consoles=())
    )
    assert "consoles" not in {p["id"] for p in sz.access_control(
        cfg, "usrpwd", sz.Roles(consoles=()))["policies"]}
    # on a site: one console per team, with that team's rights only
    cfgs = [_team("alpha"), _team("beta")]
    names = sz.site_identities(cfgs, sz.Roles(consoles=("alpha.page",)))
    assert "alpha.page" in names and "beta.page" not in names
    assert sz.main(["names", "--config", str(SQUARE4), "--console", "page"]) == 0
