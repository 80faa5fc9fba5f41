"""Identities and access control on the rig's zenoh sessions (docs/security.md).

Attackers are separate processes with a plain ``import zenoh`` session
(tests/zenoh_probe.py) or separate project sessions with a wrong identity; the daemon
and the plant simulator are real processes where the behaviour crosses them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID
from test_operator import Live, free_port, wait_for

from roller_rig.drivers.can_link import error_frame
from roller_rig.drivers.can_rig import RigCanInterface, TorqueCommand
from roller_rig.drivers.registry import BusConfig
from roller_rig.drivers.zenoh_can import BATCH_PREFIX, pack_frame
from roller_rig.drivers.zenoh_session import (
    ROLES,
    Grant,
    ZenohSessionConfig,
    acl_document,
    key_files,
    open_session,
)
from roller_rig.rig.config import from_table, load_toml
from roller_rig.rig.daemon.client import OperatorClient
from roller_rig.rig.daemon.config import load_operator_config
from roller_rig.rig.errors import ConfigError, InitializationError
from roller_rig.rig.sim.faults import commander_grants, status_key
from roller_rig.rig.sim.simulator import DEFAULT_PLANT_SIM_TOML, CommandConfig

RIG = [sys.executable, "-m", "roller_rig.rig.cli"]
PROBE = Path(__file__).with_name("zenoh_probe.py")


def probe(endpoint: str, tls: dict[str, Any] | None, actions: list[dict[str, Any]],
          wait_link_s: float = 3.0) -> dict[str, Any]:
    """Run tests/zenoh_probe.py; its JSON result."""
    spec = {"endpoint": endpoint, "tls": tls, "actions": actions, "wait_link_s": wait_link_s}
    r = subprocess.run([sys.executable, str(PROBE), json.dumps(spec)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def tls_of(keys: Path, role: str | None) -> dict[str, Any]:
    cert, key = key_files(keys, role) if role else (None, None)
    return {"ca": str(keys / "ca.pem"), "cert": cert and str(cert), "key": key and str(key)}


def impostor(folder: Path, ca_from: Path, claimed: str, cert_from: Path, actual: str) -> Path:
    """A keys folder whose ``claimed`` role files hold ``actual``'s certificate and key
    from ``cert_from`` (the trust anchor from ``ca_from``): a peer that runs the
    project's code for role ``claimed`` with another identity."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    shutil.copy(ca_from / "ca.pem", folder / "ca.pem")
    for src, dst in zip(key_files(cert_from, actual), key_files(folder, claimed), strict=True):
        shutil.copy(src, dst)
    return folder


# -- keys and configuration ---------------------------------------------------------------


def test_rig_keys_init_writes_a_ca_and_one_private_certificate_per_role(tmp_path: Path) -> None:
    folder = tmp_path / "k"
    r = subprocess.run([*RIG, "keys", "init", str(folder), "--days", "30"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    for role in ROLES:
        cert_path, key_path = key_files(folder, role)
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
    assert stat.S_IMODE((folder / "ca.key").stat().st_mode) == 0o600
    again = subprocess.run([*RIG, "keys", "init", str(folder)], capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "already initialised" in again.stderr
    ok = subprocess.run([*RIG, "keys", "check", str(folder)], capture_output=True, text=True,
                        timeout=60)
    assert ok.returncode == 0 and "permissions ok" in ok.stdout
    (folder / "operator.key").chmod(0o644)
    bad = subprocess.run([*RIG, "keys", "check", str(folder)], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 1 and "operator.key is readable by group or others" in bad.stdout


def test_session_config_is_secure_by_default_and_says_what_is_wrong(tmp_path: Path) -> None:
    cfg = ZenohSessionConfig()
    assert cfg.security == "mtls" and not cfg.allow_remote
    assert load_operator_config().zenoh.listen == ("tls/127.0.0.1:7470",)
    with pytest.raises(ConfigError, match=r"not on loopback.*allow_remote = true"):
        ZenohSessionConfig(listen=("tls/0.0.0.0:7460",))
    with pytest.raises(ConfigError, match=r"not on loopback"):
        ZenohSessionConfig(listen=("tls/192.168.1.20:7460",))
    assert ZenohSessionConfig(listen=("tls/0.0.0.0:7460",), allow_remote=True).allow_remote
    assert ZenohSessionConfig(listen=("tls/[::1]:7460", "tls/localhost:7461")).listen
    with pytest.raises(ConfigError, match=r"not encrypted.*'tls/127.0.0.1:7460'.*'none'"):
        ZenohSessionConfig(listen=("tcp/127.0.0.1:7460",))
    assert ZenohSessionConfig(listen=("tcp/127.0.0.1:7460",), security="none").listen
    with pytest.raises(ConfigError, match=r"'role'.*not one of"):
        from_table(ZenohSessionConfig, {"role": "root"}, "t")
    with pytest.raises(ConfigError, match="must be absolute"):
        ZenohSessionConfig(keys="keys")
    with pytest.raises(InitializationError, match=r"missing .*ca.pem.*rig keys init"):
        open_session(ZenohSessionConfig(keys=str(tmp_path / "none")))
    with pytest.raises(ConfigError, match="unknown: publish"):
        Grant(("operator",), ("publish",), ("a/b",))
    doc = acl_document([Grant(("operator", "observer"), ("put",), ("a/**",))])
    assert doc["default_permission"] == "deny" and doc["enabled"]
    assert doc["subjects"] == [{"id": "role-observer", "cert_common_names": ["observer"]},
                               {"id": "role-operator", "cert_common_names": ["operator"]}]


# -- the operator interface -----------------------------------------------------------------


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    lv = Live(tmp_path)
    try:
        yield lv
    finally:
        lv.close()


ATTACKS = [
    {"op": "get", "key": "rig/daemon/cmd/reset"},
    {"op": "get", "key": "rig/daemon/cmd/enable"},
    {"op": "get", "key": "rig/daemon/cmd/ref", "payload": '{"y": 0.002}'},
    {"op": "get", "key": "rig/daemon/cmd/record", "payload": '{"action": "stop"}'},
    {"op": "get", "key": "rig/daemon/status"},
]


def test_only_the_operator_role_commands_the_daemon(
    live: Live, rig_keys: Path, foreign_keys: Path
) -> None:
    live.wait_state("READY")
    endpoint = live.cfg.operator.zenoh.listen[0]
    port = endpoint.rsplit(":", 1)[1]
    peers = {
        "plain tcp": (f"tcp/127.0.0.1:{port}", None),
        "tls without a certificate": (endpoint, tls_of(rig_keys, None)),
        "operator certificate of another CA": (endpoint, tls_of(foreign_keys, "operator")),
        "observer": (endpoint, tls_of(rig_keys, "observer")),
    }
    for name, (ep, tls) in peers.items():
        out = probe(ep, tls, ATTACKS)
        replies = out["results"]
        assert replies[:4] == [[], [], [], []], (name, out)
        if name == "observer":  # linked and allowed to read: the refusals are the ACL's
            assert out["linked"] and json.loads(replies[4][0])["telemetry"]["state"] == "READY"
        else:
            assert not out["linked"] and replies[4] == [], (name, out)
        assert live.daemon.state().name == "READY", name
        assert live.daemon.cycle.reference.y_ref_f == 0.0, name
        assert live.daemon.recorder_status().state == "recording", name

    # the operator's certificate, same probe: every command reaches the daemon
    out = probe(endpoint, tls_of(rig_keys, "operator"), ATTACKS[1:4])
    enable, ref, stop = (json.loads(r[0]) for r in out["results"])
    assert enable["accepted"] and enable["state"] == "RUNNING", enable
    assert ref["accepted"] and ref["y_ref_f"] == 0.002, ref
    # record stop runs in the background: accepted now, the outcome in the status
    assert stop["accepted"] and stop["reason"].startswith("stopping the recording"), stop
    assert wait_for(lambda: live.daemon.recorder_status().state == "stopped", 30.0)


def test_an_observer_client_reads_but_cannot_command(live: Live) -> None:
    live.wait_state("READY")
    with OperatorClient(live.cfg.operator, role="observer") as obs:
        obs.wait_for_daemon(5.0)
        assert obs.status(5.0)["telemetry"]["state"] == "READY"
        got: list[Any] = []
        sub = obs.subscribe("telemetry/state", got.append)
        try:
            assert wait_for(lambda: bool(got), 5.0)
        finally:
            sub.undeclare()
        with pytest.raises(Exception, match="no rig daemon answering"):
            obs.command("enable", wait_s=1.0)
    assert live.daemon.state().name == "READY"


# -- the bus, with the daemon and the plant simulator as processes ---------------------------


class Rig:
    """`rig run` and `rig plant` on free ports; the plant's command port on for role
    fault (the tests read its status)."""

    def __init__(self, tmp: Path) -> None:
        self.channel = f"s{uuid.uuid4().hex[:8]}"
        self.bus_port, self.op_port, self.cmd_port = free_port(), free_port(), free_port()
        bus = [f'bus.channel="{self.channel}"',
               f'bus.zenoh.listen=["tls/127.0.0.1:{self.bus_port}"]']
        daemon = [*bus, f'operator.zenoh.listen=["tls/127.0.0.1:{self.op_port}"]',
                  "recorder.enabled=false"]
        plant = [*bus, "plant_sim.command.enabled=true",
                 f'plant_sim.command.zenoh.listen=["tls/127.0.0.1:{self.cmd_port}"]']
        self.logs = tmp
        self.daemon = self._spawn(["run", *(a for o in daemon for a in ("--set", o))], "daemon")
        self.plant = self._spawn(["plant", "--quiet", "--no-record",
                                  *(a for o in plant for a in ("--set", o))], "plant")
        cmd = ZenohSessionConfig(connect=(f"tls/127.0.0.1:{self.cmd_port}",), role="fault")
        self.commander = open_session(cmd, commander_grants(self.channel))
        self.client: OperatorClient | None = None

    def _spawn(self, argv: list[str], name: str) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{name}.log").open("wb")
        return subprocess.Popen([*RIG, *argv], stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)

    def operator(self) -> OperatorClient:
        if self.client is None:
            cfg = load_operator_config(overrides=(
                f'operator.zenoh.listen=["tls/127.0.0.1:{self.op_port}"]',))
            self.client = OperatorClient(cfg)
            self.client.wait_for_daemon(60.0)
        return self.client

    def plant_status(self) -> dict[str, Any] | None:
        for r in self.commander.get(status_key(self.channel), timeout=2.0):
            if r.ok is not None:
                doc: dict[str, Any] = json.loads(r.ok.payload.to_string())
                return doc
        return None

    def kill_daemon(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        os.killpg(self.daemon.pid, signal.SIGKILL)
        self.daemon.wait(30)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.commander.close()
        for p in (self.daemon, self.plant):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def _bus_off(rig: Rig) -> bool:
    return bool(rig.operator().status(5.0)["bus"]["bus_off"])


def test_a_forged_bus_off_needs_the_gateway_role(
    rig: Rig, rig_keys: Path, foreign_keys: Path
) -> None:
    assert wait_for(lambda: rig.plant_status() is not None, 60.0), "the plant does not answer"
    rig.operator()
    assert wait_for(lambda: rig.operator().status(5.0)["bus"] is not None, 30.0)
    assert not _bus_off(rig)
    frame = error_frame(bus_off=True)
    single = pack_frame(1, frame).hex()
    batch = (bytes.fromhex("0100000000000000") + (1).to_bytes(2, "little")
             + pack_frame(1, frame)[8:]).hex()
    attacks = [{"op": "put", "key": f"rig/can/{rig.channel}/err", "hex": single, "repeat": 20},
               {"op": "put", "key": f"{BATCH_PREFIX}/{rig.channel}", "hex": batch, "repeat": 20}]
    endpoint = f"tls/127.0.0.1:{rig.bus_port}"
    for name, ep, tls in (
        ("plain tcp", f"tcp/127.0.0.1:{rig.bus_port}", None),
        ("gateway certificate of another CA", endpoint, tls_of(foreign_keys, "gateway")),
        ("observer", endpoint, tls_of(rig_keys, "observer")),
        ("operator", endpoint, tls_of(rig_keys, "operator")),
    ):
        out = probe(ep, tls, attacks)
        assert out["linked"] == (name in ("observer", "operator")), (name, out)
        assert not _bus_off(rig), name
    # the same frames from the gateway's certificate are taken: the test can fail
    out = probe(endpoint, tls_of(rig_keys, "gateway"), attacks)
    assert out["linked"]
    assert wait_for(lambda: _bus_off(rig), 5.0)


def _forge_torque(keys: Path, rig: Rig, seconds: float) -> tuple[bool, int, int]:
    """Listen on the bus port as the controller would, with the identity in ``keys``,
    and send 5 N m torque frames with valid counters and CRCs for ``seconds`` once the
    plant has linked. Returns (linked, torque frames before, after) at the plant."""
    cfg = from_table(BusConfig, {"interface": "zenoh", "channel": rig.channel, "zenoh": {
        "listen": [f"tls/127.0.0.1:{rig.bus_port}"], "keys": str(keys)}}, "forger [bus]")
    iface = RigCanInterface(cfg)
    iface.configure()
    try:
        session = iface.link.bus.session
        linked = wait_for(lambda: bool(list(session.info.peers_zid())), 20.0)
        before = rig.plant_status()
        assert before is not None
        iface.activate(0.0)
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            k += 1
            iface.write(k * 1e-3, 1e-3, TorqueCommand(5.0, 5.0))
            time.sleep(1e-3)
        time.sleep(0.2)
        after = rig.plant_status()
        assert after is not None
        return linked, int(before["torque_frames"]), int(after["torque_frames"])
    finally:
        iface.cleanup()


def test_a_forged_torque_stream_after_the_daemon_is_killed_is_not_applied(
    rig: Rig, rig_keys: Path, tmp_path: Path
) -> None:
    rig.operator()  # the daemon is up and the plant is taking its torque frames
    assert wait_for(lambda: (rig.plant_status() or {}).get("torque_frames", 0) > 100, 60.0)
    rig.kill_daemon()
    fake = impostor(tmp_path / "fake", rig_keys, "daemon", rig_keys, "operator")
    linked, before, after = _forge_torque(fake, rig, 1.0)
    assert linked, "the plant did not reconnect to the forger"
    assert after == before, f"the plant took {after - before} forged torque frames"
    # the same forger with the daemon's certificate is obeyed: the test can fail
    linked, before, after = _forge_torque(rig_keys, rig, 1.0)
    assert linked and after > before + 100


def test_the_zenoh_can_plugin_refuses_a_peer_without_the_peer_role(
    rig_keys: Path, tmp_path: Path
) -> None:
    port, channel = free_port(), f"p{uuid.uuid4().hex[:8]}"
    daemon = can.Bus(interface="zenoh", channel=channel, listen=[f"tls/127.0.0.1:{port}"])
    fake = impostor(tmp_path / "fake", rig_keys, "gateway", rig_keys, "observer")
    try:
        for keys, delivered in ((str(fake), False), ("", True)):
            gw = can.Bus(interface="zenoh", channel=channel, role="gateway", keys=keys,
                         connect=[f"tls/127.0.0.1:{port}"])
            try:
                got: list[can.Message] = []
                stop = threading.Event()

                def pump(bus: can.BusABC = gw, stop: threading.Event = stop) -> None:
                    while not stop.is_set():
                        bus.send(can.Message(arbitration_id=0x321, data=b"x",
                                             is_extended_id=False))
                        time.sleep(0.01)

                t = threading.Thread(target=pump)
                t.start()
                deadline = time.monotonic() + (5.0 if delivered else 2.0)
                while time.monotonic() < deadline and not got:
                    m = daemon.recv(0.05)
                    if m is not None and m.arbitration_id == 0x321:
                        got.append(m)
                stop.set()
                t.join()
                assert bool(got) == delivered, keys
            finally:
                gw.shutdown()
    finally:
        daemon.shutdown()


def test_the_plant_fault_port_is_off_by_default_and_only_for_the_fault_role(
    rig: Rig, rig_keys: Path, foreign_keys: Path
) -> None:
    assert not CommandConfig().enabled
    assert load_toml(DEFAULT_PLANT_SIM_TOML)["plant_sim"]["command"]["enabled"] is False
    assert wait_for(lambda: rig.plant_status() is not None, 60.0), "the plant does not answer"
    drop = json.dumps({"fault": "drop", "frame": "LASER_F", "duration": 5.0})
    fault_key = f"rig/plant/{rig.channel}/fault"
    attacks = [{"op": "get", "key": fault_key, "payload": drop},
               {"op": "put", "key": fault_key, "hex": drop.encode().hex()},
               {"op": "get", "key": status_key(rig.channel)}]
    endpoint = f"tls/127.0.0.1:{rig.cmd_port}"
    for name, ep, tls in (
        ("plain tcp", f"tcp/127.0.0.1:{rig.cmd_port}", None),
        ("fault certificate of another CA", endpoint, tls_of(foreign_keys, "fault")),
        ("operator", endpoint, tls_of(rig_keys, "operator")),
        ("observer", endpoint, tls_of(rig_keys, "observer")),
    ):
        out = probe(ep, tls, attacks)
        assert out["results"][0] == [], (name, out)
        status = out["results"][2]
        if name == "observer":  # linked, and may read the status
            assert out["linked"] and json.loads(status[0])["faults_applied"] == 0
        else:
            assert status == [], (name, out)
        st = rig.plant_status()
        assert st is not None and st["faults_applied"] == 0 and st["command_errors"] == 0, name
    out = probe(endpoint, tls_of(rig_keys, "fault"), attacks[:1])
    assert json.loads(out["results"][0][0]) == {"ok": "drop LASER_F for 5 s now"}


def test_rig_ctl_as_observer_reads_the_status_and_cannot_stop_the_recording(
    tmp_path: Path,
) -> None:
    from test_ctl_cli import DaemonProcess

    d = DaemonProcess(tmp_path)
    try:
        d.wait_for("rig daemon running", 60.0)
        r = d.ctl("--role", "observer", "--wait", "5", "status")
        assert r.returncode == 0 and "recorder:   recording" in r.stdout, r.stderr
        r = d.ctl("--role", "observer", "--wait", "5", "record", "stop")
        assert r.returncode == 2 and "no rig daemon answering" in r.stderr, (r.stdout, r.stderr)
        r = d.ctl("--wait", "5", "status")
        assert r.returncode == 0 and "recorder:   recording" in r.stdout, r.stderr
        r = d.ctl("--wait", "5", "record", "stop")
        assert r.returncode == 0 and "accepted: stopping the recording" in r.stdout, r.stdout
        assert wait_for(
            lambda: "recorder:   stopped" in d.ctl("--wait", "5", "status").stdout, 30.0
        )
    finally:
        d.proc.terminate()
        d.proc.wait(30)
