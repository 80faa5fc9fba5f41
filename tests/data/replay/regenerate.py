"""Regenerate the replay regression reference (tests/test_replay_regression.py).

    .venv/bin/python -m tests.data.replay.regenerate

Runs the main job's scenario as separate processes over zenoh on loopback: ``rig plant``
(the simulated rig, default config/plant-sim.toml) and ``rig run`` (the daemon, default
config/rig.toml, recording on), on free ports and a private bus channel. The operator
client (rig/operator.py OperatorClient, what ``rig ctl`` uses) scripts it: wait for
READY, enable, hold 0.4 s, step the reference by +2 mm on both bridges, hold 1.2 s,
disable, 0.1 s more; then SIGTERM to both. Only the recording's size settings differ
from the defaults (they change what is logged, not what the controller does):
``daemon.timing_decimation`` and ``daemon.health_decimation`` 100 (loop timing and bus
health at 10 Hz) and one large zstd chunk per ``recorder.flush_interval_s`` of 10 s, which
keeps the file under 1 MB, and the watchdog thresholds (:data:`TOLERANT_WATCHDOGS`).

Writes tests/data/replay/reference.mcap (the recording) and
tests/data/replay/expected.json (the torques the controller produced, per cycle, taken
from the log's /cmd/torque). Before writing, the recording is replayed with the current
controller and must match its own commands exactly; otherwise nothing is written.
Needs a few seconds of two cores; run it when the controller changes on purpose, and
commit both files.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

HERE = Path(__file__).resolve().parent
REFERENCE_LOG = HERE / "reference.mcap"
EXPECTED = HERE / "expected.json"
STEP_M = 0.002
"""The reference step [m] (paper, Figures 8 and 9)."""


TOLERANT_WATCHDOGS = (
    "e2e_failure_limit=1000000",
    "overrun_limit=1000000",
    "laser_timeout_cycles=2000",
    "plant_heartbeat_timeout_cycles=2000",
    "converter_heartbeat_timeout_cycles=2000",
)
"""Watchdog thresholds relaxed for the recording: on the shared 2-core development
machine the plant simulator loses real time (late and missing frames), which the default
thresholds (config/safety.toml) rightly treat as a sick rig and keep the daemon from
READY. The reference needs a controller run, not a healthy rig; the safety settings do
not enter the controller's step, only its enable flag and torque limit, both logged."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _end(proc: subprocess.Popen[str], name: str) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=20.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10.0)
    return f"--- {name} (exit {proc.returncode})\n{out}"


def record(work: Path) -> Path:
    """Run the scenario; return the recording's path (inside ``work``)."""
    from roller_rig.drivers.zenoh_session import KEYS_ENV
    from roller_rig.rig.daemon.client import OperatorClient
    from roller_rig.rig.daemon.config import load_operator_config
    from roller_rig.rig.tools.keys import ensure_keys

    if not os.environ.get(KEYS_ENV):  # the sessions are secured: development keys
        ensure_keys(work / "keys")
        os.environ[KEYS_ENV] = str(work / "keys")
    bus_port, op_port, cmd_port = _free_port(), _free_port(), _free_port()
    channel = f"replay{uuid.uuid4().hex[:8]}"
    rec_dir = work / "rec"
    listen_bus = f'["tls/127.0.0.1:{bus_port}"]'
    op_endpoint = f"tls/127.0.0.1:{op_port}"
    rig = [sys.executable, "-m", "roller_rig.rig.cli"]
    daemon = subprocess.Popen(
        [*rig, "run",
         "--set", f'bus.channel="{channel}"',
         "--set", f"bus.zenoh.listen={listen_bus}",
         "--set", f'operator.zenoh.listen=["{op_endpoint}"]',
         "--set", f'recorder.directory="{rec_dir}"',
         "--set", "recorder.chunk_size=16777216",
         "--set", "recorder.flush_interval_s=10.0",
         "--set", "daemon.timing_decimation=100",
         "--set", "daemon.health_decimation=100",
         *(a for key in TOLERANT_WATCHDOGS for a in ("--set", f"safety.{key}"))],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=work,
    )
    plant = subprocess.Popen(
        [*rig, "plant", "--quiet", "--no-record",
         "--set", f'bus.channel="{channel}"',
         "--set", f"bus.zenoh.listen={listen_bus}",
         "--set", f'plant_sim.command.zenoh.listen=["tls/127.0.0.1:{cmd_port}"]'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=work,
    )
    outputs = ""
    try:
        cfg = load_operator_config()
        with OperatorClient(cfg, (op_endpoint,)) as client:
            client.wait_for_daemon(30.0)
            deadline = time.monotonic() + 30.0
            state = ""
            while time.monotonic() < deadline:
                state = str(client.status(5.0)["telemetry"]["state"])
                if state == "READY":
                    break
                time.sleep(0.1)
            if state != "READY":
                fault = client.status(5.0)
                raise RuntimeError(f"the daemon did not become READY (state {state}): "
                                   f"{json.dumps(fault.get('telemetry'))} "
                                   f"bus {json.dumps(fault.get('bus'))}")
            for name, args, hold in (("enable", None, 0.4),
                                     ("ref", {"y": STEP_M, "bridge": "both",
                                              "relative": True}, 1.2),
                                     ("disable", None, 0.1)):
                answer = client.command(name, args, 5.0)
                if not answer.get("accepted"):
                    raise RuntimeError(f"{name} refused: {answer}")
                time.sleep(hold)
    finally:
        outputs += _end(daemon, "rig run")
        outputs += _end(plant, "rig plant")
        sys.stdout.write(outputs)
    logs = sorted(rec_dir.glob("*.mcap"))
    if len(logs) != 1 or daemon.returncode != 0:
        raise RuntimeError(f"expected one recording and a clean stop, got {logs}")
    return logs[0]


def write_reference(log: Path) -> None:
    """Check that the log replays exactly, then write reference.mcap and expected.json."""
    from roller_rig.rig.tools.replay import load_replay_log, replay

    data = load_replay_log(log)
    result = replay(data)
    if not result.exact:
        raise RuntimeError(f"the new recording does not replay exactly: {result.summary()}")
    shutil.copyfile(log, REFERENCE_LOG)
    doc = {
        "about": "torques the controller produced for reference.mcap, per cycle "
                 "(its /cmd/torque); regenerate: .venv/bin/python -m "
                 "tests.data.replay.regenerate",
        "t_ns": [int(x) for x in data.t_ns],
        "tau_f": [float(x) for x in data.tau_f],
        "tau_r": [float(x) for x in data.tau_r],
    }
    EXPECTED.write_text(json.dumps(doc) + "\n")
    sys.stdout.write(
        f"wrote {REFERENCE_LOG} ({REFERENCE_LOG.stat().st_size} bytes, {data.cycles} cycles, "
        f"{result.summary()}) and {EXPECTED} ({EXPECTED.stat().st_size} bytes)\n"
    )


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="rig-replay-") as tmp:
        write_reference(record(Path(tmp)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
