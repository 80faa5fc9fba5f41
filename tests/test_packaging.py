"""The installable package: the wheel, the installed commands, the systemd unit.

The slow tests build the wheel from a copy of the sources, install it into a fresh venv
and run the commands from another directory, as a deployment does (docs/deploy.md). The
fresh venv takes its dependencies from the test environment's site-packages through a
.pth file, so no network is needed; a path line in a .pth file does not run the .pth
files of that folder, so the editable install of this checkout stays invisible there
(test_installed_imports_come_from_the_wheel checks it).
"""

from __future__ import annotations

import importlib.metadata
import os
import shlex
import shutil
import socket
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy" / "rig-daemon.service"
DEPLOY_DOC = ROOT / "docs" / "deploy.md"
RIG = str(Path(sys.executable).with_name("rig"))

VENV = "/opt/roller-rig/venv"
"""The deployment's venv (docs/deploy.md)."""
ETC = "/etc/roller-rig"
"""The deployment's configuration folder."""
SOURCES = ("rig", "control", "plant", "drivers", "config")
"""The folders the package is built from (pyproject.toml [tool.setuptools.package-dir])."""


def project_version() -> str:
    with (ROOT / "pyproject.toml").open("rb") as fh:
        version: str = tomllib.load(fh)["project"]["version"]
    return version


def unit_options() -> dict[str, list[str]]:
    """Key -> values of the unit file (continuation lines joined, comments dropped)."""
    options: dict[str, list[str]] = {}
    logical = ""
    for line in UNIT.read_text().splitlines():
        if logical:
            logical += " " + line.strip()
        elif line.startswith(("#", ";", "[")) or not line.strip():
            continue
        else:
            logical = line.strip()
        if logical.endswith("\\"):
            logical = logical[:-1].rstrip()
            continue
        key, value = logical.split("=", 1)
        options.setdefault(key.strip(), []).append(value.strip())
        logical = ""
    return options


def exec_start() -> list[str]:
    (line,) = unit_options()["ExecStart"]
    return shlex.split(line)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def run(cmd: Sequence[str], cwd: Path, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return subprocess.run(
        list(cmd), cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


def verify_unit(unit_text: str, folder: Path) -> subprocess.CompletedProcess[str]:
    """``systemd-analyze verify`` of ``unit_text`` saved under the unit's own name."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / UNIT.name
    path.write_text(unit_text)
    return run(["systemd-analyze", "verify", str(path)], cwd=folder, timeout=60.0)


# ---------------------------------------------------------------- without the wheel


def test_version_is_the_distribution_metadata(tmp_path: Path) -> None:
    r = run([RIG, "--version"], cwd=tmp_path, timeout=60.0)
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"rig {importlib.metadata.version('roller-rig')}\n"
    assert r.stdout == f"rig {project_version()}\n"


def test_unit_runs_the_installed_rig_with_the_etc_configuration() -> None:
    opts = unit_options()
    argv = exec_start()
    assert argv[0] == f"{VENV}/bin/rig"
    assert argv[1:4] == ["run", "--config", f"{ETC}/rig.toml"]
    assert opts["User"] == ["rig"] and opts["Group"] == ["rig"]
    # systemd creates the working directory (StateDirectory) and /etc/roller-rig
    assert opts["WorkingDirectory"] == [f"/var/lib/{opts['StateDirectory'][0]}"]
    assert opts["ConfigurationDirectory"] == [Path(ETC).name]


def test_deploy_doc_creates_what_the_unit_names() -> None:
    doc = DEPLOY_DOC.read_text()
    argv = exec_start()
    assert f"python3 -m venv {VENV}" in doc
    assert f"{VENV}/bin/pip install roller_rig-" in doc
    assert f"install -d {ETC}" in doc
    user = unit_options()["User"][0]
    assert f"useradd --system --user-group --no-create-home --home-dir /var/lib/roller-rig " \
        f"--shell /usr/sbin/nologin {user}" in doc
    assert f"cp deploy/{UNIT.name} /etc/systemd/system/" in doc
    assert " ".join(argv[:4]) in doc


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not installed (apt-get install systemd; .ci/run installs it)",
)
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    """The unit as shipped, except its ExecStart binary: systemd-analyze verify refuses
    a binary that does not exist, and /opt/roller-rig/venv/bin/rig exists only on a
    deployed machine, so the copy names this environment's rig (an installed console
    script of the same distribution). Everything else is verified as it is; warnings
    (unknown keys, bad values) fail the test as errors do."""
    text = UNIT.read_text()
    shipped = f"ExecStart={VENV}/bin/rig "
    assert text.count(shipped) == 1
    r = verify_unit(text.replace(shipped, f"ExecStart={RIG} "), tmp_path)
    assert r.returncode == 0 and not r.stdout and not r.stderr, r.stdout + r.stderr


# ---------------------------------------------------------------- the wheel, installed


@dataclass(frozen=True)
class Installed:
    wheel: Path
    venv: Path
    site: Path
    cwd: Path

    @property
    def rig(self) -> str:
        return str(self.venv / "bin" / "rig")

    @property
    def python(self) -> str:
        return str(self.venv / "bin" / "python")


def build_wheel(work: Path) -> Path:
    """``pip wheel --no-deps`` of a clean copy of the sources (no stale build/ tree)."""
    src = work / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for folder in SOURCES:
        shutil.copytree(
            ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
        )
    dist = work / "dist"
    r = run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "--no-index", "--quiet", "-w", str(dist), str(src)],
        cwd=work,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = dist.glob("roller_rig-*.whl")
    return wheel


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    work = tmp_path_factory.mktemp("wheel")
    wheel = build_wheel(work)
    venv = work / "venv"
    r = run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=work)
    assert r.returncode == 0, r.stderr
    # The wheel first, while the venv sees nothing else; --no-deps: the dependencies
    # come from the test environment's site-packages (the .pth file below).
    r = run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
         "--no-deps", "--no-index", "--quiet", str(wheel)],
        cwd=work,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    purelib = "import sysconfig; print(sysconfig.get_path('purelib'))"
    r = run([str(venv / "bin" / "python"), "-c", purelib], cwd=work)
    site = Path(r.stdout.strip())
    (site / "test-environment.pth").write_text(sysconfig.get_path("purelib") + "\n")
    cwd = work / "elsewhere"
    cwd.mkdir()
    return Installed(wheel=wheel, venv=venv, site=site, cwd=cwd)


@pytest.mark.slow
def test_wheel_holds_only_roller_rig(installed: Installed) -> None:
    """Only roller_rig/ and its dist-info at the top level: the package cannot replace or
    (on uninstall) remove another distribution's modules, e.g. python-control's
    `control`."""
    version = project_version()
    with zipfile.ZipFile(installed.wheel) as z:
        tops = {name.split("/", 1)[0] for name in z.namelist()}
        top_level = z.read(f"roller_rig-{version}.dist-info/top_level.txt").decode().split()
    assert tops == {"roller_rig", f"roller_rig-{version}.dist-info"}
    assert top_level == ["roller_rig"]
    # what pip uninstall removes: the RECORD of the installed distribution
    record = (installed.site / f"roller_rig-{version}.dist-info" / "RECORD").read_text()
    outside = [
        line.split(",", 1)[0]
        for line in record.splitlines()
        if not line.startswith(("roller_rig/", f"roller_rig-{version}.dist-info/"))
    ]
    assert outside == ["../../../bin/rig"]


@pytest.mark.slow
def test_installed_imports_come_from_the_wheel(installed: Installed) -> None:
    code = (
        "import roller_rig, roller_rig.rig.config as c, roller_rig.control.cascade as k\n"
        "print(*roller_rig.__path__, c.__file__, k.__file__, c.CONFIG_DIR, sep='\\n')"
    )
    r = run([installed.python, "-c", code], cwd=installed.cwd)
    assert r.returncode == 0, r.stderr
    paths = r.stdout.split()
    assert len(paths) == 4, paths
    for p in paths:
        assert Path(p).is_relative_to(installed.site), (p, paths)
    # the configuration is package data of the wheel
    assert Path(paths[-1], "rig.toml").is_file() and Path(paths[-1], "rig.dbc").is_file()


SHORT_COMMANDS = {
    "version": ["--version"],
    "params": ["params"],
    "eig": ["eig", "--vmin", "0.5", "--vmax", "5", "--step", "0.5"],
    "sim-step": ["sim", "step", "--v-roller", "2", "--duration", "0.3"],
    "busload": ["busload"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SHORT_COMMANDS))
def test_installed_command_runs_from_another_directory(installed: Installed, name: str) -> None:
    r = run([installed.rig, *SHORT_COMMANDS[name]], cwd=installed.cwd)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "file not found" not in out, out
    if name == "version":
        assert r.stdout == f"rig {project_version()}\n"


@pytest.mark.slow
def test_installed_daemon_runs_the_units_command(installed: Installed, tmp_path: Path) -> None:
    """The deployment of docs/deploy.md in a temporary root: the package's configuration
    copied to <root>/etc/roller-rig, the unit's ExecStart with /opt/roller-rig/venv and
    /etc/roller-rig pointed there, run from <root>/var/lib/roller-rig (the unit's working
    directory). Test overrides after the unit's: python-can's virtual bus (no plant),
    100 Hz to spare the shared machine, no real-time options, a free operator port, 1 s."""
    r = run([installed.python, "-c",
             "from roller_rig.rig.config import CONFIG_DIR; print(CONFIG_DIR)"], cwd=tmp_path)
    config_dir = Path(r.stdout.strip())
    etc = tmp_path / ETC.lstrip("/")
    etc.mkdir(parents=True)
    for f in [*config_dir.glob("*.toml"), config_dir / "rig.dbc"]:
        shutil.copy(f, etc)
    workdir = tmp_path / "var" / "lib" / "roller-rig"
    workdir.mkdir(parents=True)
    argv = [
        a.replace(VENV, str(installed.venv)).replace(ETC, str(etc)) for a in exec_start()
    ]
    assert argv[0] == installed.rig and argv[3] == str(etc / "rig.toml")
    port = free_port()
    argv += [
        "--set", 'bus.interface="virtual"',
        "--set", "loop.rate_hz=100.0", "--set", "controller.f_s=100.0",
        "--set", "loop.sched_fifo_priority=0", "--set", "loop.cpu_affinity=[]",
        "--set", "loop.mlockall=false",
        "--set", f'operator.zenoh.listen=["tls/127.0.0.1:{port}"]',
        "--duration", "1",
    ]
    r = run(argv, cwd=workdir, timeout=120.0)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "file not found" not in out, out
    assert "rig daemon running" in out, out
    assert list((workdir / "recordings").glob("*.mcap")), out
    if shutil.which("systemd-analyze") is not None:
        text = UNIT.read_text().replace(f"ExecStart={VENV}/bin/rig ", f"ExecStart={installed.rig} ")
        v = verify_unit(text, tmp_path / "unit")
        assert v.returncode == 0 and not v.stdout and not v.stderr, v.stdout + v.stderr
