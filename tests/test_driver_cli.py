"""Tests of ``fleet-driver`` (drivers/cli.py) as a real process over loopback Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from fleetd.kinematics import to_wheels
from fleetd.runtime.keys import DriverStateMsg, Keys, PoseMsg, parse
from tests.zenoh_util import client_conf, endpoint, free_port, router

ROOT = Path(__file__).resolve().parents[1]
SQUARE4 = ROOT / "config" / "square4.yaml"
BIN = Path(sys.executable).parent
KEYS = Keys("demo")
ZENOH_CLI = [str(BIN / "zenoh")]
R, B = 0.165, 0.555


def wait_until(pred: Callable[[], bool], timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def cmd(v: float, omega: float, seq: int = 0) -> bytes:
    w = to_wheels(np.array([[v, omega]]), R, B)[0]
    msg = {"t": time.time(), "seq": seq, "v": v, "omega": omega}
    msg.update(left=float(w[0]), right=float(w[1]))
    return json.dumps(msg).encode()


def start_driver(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [str(BIN / "fleet-driver"), *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture
def net() -> Iterator[tuple[int, zenoh.Session]]:
    """A loopback router on a free port and an operator session connected to it."""
    port = free_port()
    with router(port):
        op = zenoh.open(client_conf(port))
        try:
            yield port, op
        finally:
            op.close()


class Poses:
    def __init__(self, op: zenoh.Session, robot: str) -> None:
        self.msgs: list[PoseMsg] = []
        self.sub = op.declare_subscriber(KEYS.pose(robot), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.msgs.append(parse(PoseMsg, sample.payload.to_bytes()))


def stop(proc: subprocess.Popen[str], sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"fleet-driver did not exit after {signal.Signals(sig).name}: {err}")
    return proc.returncode, err


def test_driver_publishes_pose_moves_and_exits_0_on_sigint(
    net: tuple[int, zenoh.Session], tmp_path: Path
) -> None:
    """The process publishes its pose, follows commands, stops on the deadman, exits 0 on SIGINT."""
    port, op = net
    poses = Poses(op, "r2")
    rec = tmp_path / "r2.jsonl"
    proc = start_driver(
        "--config", str(SQUARE4), "--robot", "r2", "--backend", "fake",
        "--connect", endpoint(port), "--record", str(rec),
    )  # fmt: skip
    try:
        assert wait_until(lambda: len(poses.msgs) >= 3), proc.stderr
        first = poses.msgs[0]
        assert (first.x, first.y) == pytest.approx((3.10, -3.10))
        for i in range(10):
            op.put(KEYS.cmd("r2"), cmd(0.5, 0.0, seq=i))
            time.sleep(0.03)
        assert wait_until(lambda: poses.msgs[-1].x > first.x + 0.02)
        # commands stopped: the deadman zeroes the wheels
        assert wait_until(
            lambda: (lambda r: r[-1]["deadman"] and r[-1]["sent"] == [0, 0])(records(rec))
        )
        code, err = stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    lines = records(rec)
    assert any(r["sent"][0] > 0 for r in lines)
    assert lines[-1]["event"] == "shutdown"
    assert lines[-1]["sent"] == [0.0, 0.0] and lines[-1]["applied"] == [0.0, 0.0]
    alive = {str(r.ok.key_expr) for r in op.liveliness().get(KEYS.alive_wildcard) if r.ok}
    assert KEYS.alive("r2") not in alive


def test_estop_from_zenoh_cli_without_daemon_then_sigterm(
    net: tuple[int, zenoh.Session], tmp_path: Path
) -> None:
    """A `zenoh put` on estop stops a moving driver at once (no daemon); SIGTERM exits 0."""
    port, op = net
    rec = tmp_path / "r1.jsonl"
    states: list[DriverStateMsg] = []
    op.declare_subscriber(
        KEYS.state("r1"), lambda s: states.append(parse(DriverStateMsg, s.payload.to_bytes()))
    )
    proc = start_driver(
        "--config", str(SQUARE4), "--robot", "r1",
        "--connect", endpoint(port), "--record", str(rec), "--rate", "50",
    )  # fmt: skip
    try:
        assert wait_until(lambda: len(states) > 0), proc.stderr
        seq = 0

        def moving() -> bool:
            nonlocal seq
            seq += 1
            op.put(KEYS.cmd("r1"), cmd(0.3, 0.2, seq=seq))
            return rec.exists() and any(r["sent"][0] > 0 for r in records(rec)[-3:])

        assert wait_until(moving)
        subprocess.run(
            [*ZENOH_CLI, "--connect", endpoint(port), "--cfg", "scouting/multicast/enabled:false",
             "put", "-k", KEYS.estop, "-v", "stop!"],
            check=True, timeout=30, capture_output=True,
        )  # fmt: skip
        assert wait_until(lambda: any(m.estopped for m in states))
        for i in range(5):  # the daemon (or anyone) keeps commanding: ignored
            op.put(KEYS.cmd("r1"), cmd(0.3, 0.2, seq=seq + i + 1))
            time.sleep(0.02)
        time.sleep(0.1)
        code, err = stop(proc, signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    lines = records(rec)
    i_stop = next(i for i, r in enumerate(lines) if r["event"] == "estop")
    assert lines[i_stop]["sent"] == [0.0, 0.0] and lines[i_stop]["estopped"]
    after = lines[i_stop + 1 :]
    assert after and all(r["sent"] == [0.0, 0.0] and r["estopped"] for r in after)
    assert lines[-1]["event"] == "shutdown"


def write_config(tmp_path: Path, **changes: Any) -> Path:
    data = yaml.safe_load(SQUARE4.read_text())
    data.update(changes)
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize(
    "case",
    [
        "unknown robot",
        "invalid config",
        "missing file",
        "not yaml",
        "wrong option",
        "bad rate",
        "missing zenoh config",
        "bad zenoh config",
        "unknown robot in --robots",
        "repeated robot in --robots",
        "device option with --all",
        "lidar fault with can",
        "negative lidar fault",
    ],
)
def test_bad_input_exits_2_with_one_line(case: str, tmp_path: Path) -> None:
    """Bad config, unknown robot or bad options: exit 2, one error line, no session opened."""
    port = free_port()  # nothing listens there: reaching the network would fail differently
    args = ["--robot", "r1", "--connect", endpoint(port)]
    if case == "unknown robot":
        args = ["--config", str(SQUARE4), "--robot", "r7", "--connect", endpoint(port)]
    elif case == "invalid config":
        cfg = write_config(
            tmp_path,
            robot={"wheel_speed_min": 1.0, "wheel_speed_max": 6.0},
            rate_hz=-1,
        )
        args += ["--config", str(cfg)]
    elif case == "missing file":
        args += ["--config", str(tmp_path / "nope.yaml")]
    elif case == "not yaml":
        p = tmp_path / "c.yaml"
        p.write_text("fleet: [unclosed\n")
        args += ["--config", str(p)]
    elif case == "wrong option":
        args += ["--config", str(SQUARE4), "--backend", "fake", "--port", "/dev/ttyUSB0"]
    elif case == "bad rate":
        args += ["--config", str(SQUARE4), "--rate", "0"]
    elif case == "missing zenoh config":
        args += ["--config", str(SQUARE4), "--zenoh-config", str(tmp_path / "nope.json5")]
    elif case == "unknown robot in --robots":
        args = ["--config", str(SQUARE4), "--robots", "r1,r9", "--connect", endpoint(port)]
    elif case == "repeated robot in --robots":
        args = ["--config", str(SQUARE4), "--robots", "r1,r1", "--connect", endpoint(port)]
    elif case == "device option with --all":
        args = ["--config", str(SQUARE4), "--all", "--backend", "can", "--channel", "can0",
                "--connect", endpoint(port)]  # fmt: skip
    elif case == "lidar fault with can":
        args += ["--config", str(SQUARE4), "--backend", "can", "--lidar-fail-after-m", "1"]
    elif case == "negative lidar fault":
        args += ["--config", str(SQUARE4), "--backend", "fake", "--lidar-fail-after-s", "-1"]
    elif case == "bad zenoh config":
        p = tmp_path / "z.json5"
        p.write_text("{mode: 'client', connect: {endpoints: [")
        args += ["--config", str(SQUARE4), "--zenoh-config", str(p)]
    proc = start_driver(*args)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("fleet-driver: error: ")


def test_all_robots_in_one_process_each_with_its_own_token_record_and_estop(
    net: tuple[int, zenoh.Session], tmp_path: Path
) -> None:
    """--all: one process drives every robot (own pose, token, record); SIGINT zeroes them all."""
    port, op = net
    poses = {r: Poses(op, r) for r in ("r1", "r2", "r3", "r4")}
    rec = tmp_path / "drivers.jsonl"
    proc = start_driver(
        "--config", str(SQUARE4), "--all", "--backend", "fake",
        "--connect", endpoint(port), "--record", str(rec),
    )  # fmt: skip
    try:
        assert wait_until(lambda: all(len(p.msgs) >= 3 for p in poses.values())), proc.stderr
        alive = {str(r.ok.key_expr) for r in op.liveliness().get(KEYS.alive_wildcard) if r.ok}
        assert {KEYS.alive(r) for r in poses} <= alive
        x0 = poses["r3"].msgs[-1].x
        for i in range(10):
            op.put(KEYS.cmd("r3"), cmd(0.5, 0.0, seq=i))
            time.sleep(0.03)
        assert wait_until(lambda: poses["r3"].msgs[-1].x > x0 + 0.02)
        assert poses["r1"].msgs[-1].x == pytest.approx(poses["r1"].msgs[0].x)  # only r3 moved
        op.put(KEYS.estop, b"")
        assert wait_until(
            lambda: all(
                any(ln["event"] == "estop" for ln in records(tmp_path / f"drivers-{r}.jsonl"))
                for r in poses
            )
        )
        code, err = stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    for r in poses:
        lines = records(tmp_path / f"drivers-{r}.jsonl")
        assert lines[-1]["event"] == "shutdown" and lines[-1]["sent"] == [0.0, 0.0]
        assert {ln["robot"] for ln in lines} == {r}


def test_lidar_fail_after_s_kills_the_fake_lidar_of_a_running_driver(
    net: tuple[int, zenoh.Session],
) -> None:
    """--lidar-fail-after-s: points, then none; state sensor_stale naming the fake lidar."""
    port, op = net
    points: list[float] = []
    states: list[DriverStateMsg] = []
    subs = [
        op.declare_subscriber(KEYS.obstacles("r1"), lambda s: points.append(time.time())),
        op.declare_subscriber(
            KEYS.state("r1"), lambda s: states.append(parse(DriverStateMsg, s.payload.to_bytes()))
        ),
    ]
    proc = start_driver(
        "--config", str(SQUARE4), "--robot", "r1", "--backend", "fake",
        "--connect", endpoint(port), "--lidar-fail-after-s", "1.0",
    )  # fmt: skip
    try:

        def died() -> DriverStateMsg | None:  # (before its first tick it has no scan yet)
            return next((st for st in states if st.sensor_stale and st.sensor_age_ms), None)

        assert wait_until(lambda: died() is not None), proc.stderr
        stale = died()
        assert stale is not None
        assert stale.sensing and stale.sensor == "fake lidar"
        assert stale.sensor_age_ms is not None and stale.sensor_age_ms > 500.0
        # it scanned before: at fake.lidar_hz (10 Hz) for its first second, about 10 scans (the
        # bound was "more than 10" when the fake lidar scanned at every 50 Hz tick)
        assert len(points) >= 5
        n = len(points)
        time.sleep(0.5)
        assert len(points) == n  # and publishes nothing since
        code, err = stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
        for sub in subs:
            sub.undeclare()
    assert code == 0, err
