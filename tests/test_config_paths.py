"""Paths inside a configuration file resolve against that file's folder.

A deployment copies the configuration folder anywhere (e.g. /etc/roller-rig) and edits
it there: the copy's files must be the ones read, from any working directory, and a file
one of them names but that is missing must be refused naming the file and the key.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from roller_rig.drivers.registry import load_bus_config
from roller_rig.plant.params import load_plant_params
from roller_rig.rig.config import CONFIG_DIR, config_file
from roller_rig.rig.daemon.config import load_rig_config
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.sim.simulator import load_setup


@pytest.fixture
def etc(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A copy of the package's configuration folder, the working directory elsewhere."""
    folder = tmp_path / "etc" / "roller-rig"
    shutil.copytree(CONFIG_DIR, folder, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return folder


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert text.count(old) == 1, f"{path}: {old!r} is not there exactly once"
    path.write_text(text.replace(old, new))


def test_config_file_resolves_against_the_naming_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.toml").write_text("")
    source = tmp_path / "rig.toml"
    assert config_file("sub/a.toml", source, "[files] loop") == tmp_path / "sub" / "a.toml"
    absolute = tmp_path / "sub" / "a.toml"
    assert config_file(str(absolute), Path("/nowhere/rig.toml"), "[files] loop") == absolute


def test_config_file_missing_names_source_key_and_path(tmp_path: Path) -> None:
    source = tmp_path / "rig.toml"
    with pytest.raises(ConfigError) as exc:
        config_file("gone.toml", source, "[files] safety")
    msg = str(exc.value)
    assert str(source) in msg
    assert "[files] safety" in msg
    assert str(tmp_path / "gone.toml") in msg
    assert "file not found" in msg


def test_daemon_reads_the_copied_folder(etc: Path) -> None:
    _edit(etc / "safety.toml", "laser_timeout_cycles = 10", "laser_timeout_cycles = 17")
    _edit(etc / "bus.toml", 'channel = "rig0"', 'channel = "etc0"')
    cfg = load_rig_config(etc / "rig.toml")
    assert cfg.safety.laser_timeout_cycles == 17
    assert cfg.bus.channel == "etc0"
    assert cfg.bus.dbc_path == etc / "rig.dbc"
    assert all(Path(src).parent == etc for src in cfg.sources.values()), cfg.sources


def test_daemon_component_file_in_a_subfolder(etc: Path) -> None:
    (etc / "site").mkdir()
    (etc / "safety.toml").rename(etc / "site" / "safety.toml")
    _edit(etc / "rig.toml", 'safety = "safety.toml"', 'safety = "site/safety.toml"')
    cfg = load_rig_config(etc / "rig.toml")
    assert cfg.sources["safety"] == str(etc / "site" / "safety.toml")


def test_daemon_missing_component_names_file_and_key(etc: Path) -> None:
    (etc / "safety.toml").unlink()
    with pytest.raises(ConfigError) as exc:
        load_rig_config(etc / "rig.toml")
    msg = str(exc.value)
    assert str(etc / "rig.toml") in msg and "[files] safety" in msg
    assert str(etc / "safety.toml") in msg and "file not found" in msg


def test_daemon_missing_dbc_names_bus_file_and_key(etc: Path) -> None:
    (etc / "rig.dbc").unlink()
    with pytest.raises(ConfigError) as exc:
        load_rig_config(etc / "rig.toml")
    msg = str(exc.value)
    assert str(etc / "bus.toml") in msg and "[bus] dbc" in msg and "file not found" in msg


def test_files_override_resolves_against_rig_toml(etc: Path) -> None:
    shutil.copy(etc / "safety.toml", etc / "safety-site.toml")
    _edit(etc / "safety-site.toml", "laser_timeout_cycles = 10", "laser_timeout_cycles = 12")
    cfg = load_rig_config(etc / "rig.toml", ['files.safety="safety-site.toml"'])
    assert cfg.safety.laser_timeout_cycles == 12


def test_bus_file_resolves_its_dbc(etc: Path) -> None:
    (etc / "proto").mkdir()
    (etc / "rig.dbc").rename(etc / "proto" / "rig.dbc")
    _edit(etc / "bus.toml", 'dbc = "rig.dbc"', 'dbc = "proto/rig.dbc"')
    assert load_bus_config(etc / "bus.toml").dbc_path == etc / "proto" / "rig.dbc"


def test_plant_sim_reads_the_copied_folder(etc: Path) -> None:
    _edit(etc / "plant.toml", 'name = "DLR ERG 1:5 on the roller rig"', 'name = "etc plant"')
    _edit(etc / "recorder.toml", "chunk_size = 65536", "chunk_size = 32768")
    setup = load_setup(etc / "plant-sim.toml", bus_path=etc / "bus.toml")
    assert setup.sim.plant_path == etc / "plant.toml"
    assert load_plant_params(setup.sim.plant_path).name == "etc plant"
    assert setup.sources["recorder"] == str(etc / "recorder.toml")
    assert setup.recorder.chunk_size == 32768
    assert setup.bus.dbc_path == etc / "rig.dbc"


def test_plant_sim_missing_plant_file_names_file_and_key(etc: Path) -> None:
    (etc / "plant.toml").unlink()
    with pytest.raises(ConfigError) as exc:
        load_setup(etc / "plant-sim.toml")
    msg = str(exc.value)
    assert str(etc / "plant-sim.toml") in msg and "[plant_sim] plant" in msg
    assert "file not found" in msg


def test_defaults_are_the_package_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = load_rig_config()
    assert cfg.path == CONFIG_DIR / "rig.toml"
    assert all(Path(src).parent == CONFIG_DIR for src in cfg.sources.values()), cfg.sources
    assert cfg.bus.dbc_path == CONFIG_DIR / "rig.dbc"
    setup = load_setup()
    assert setup.sim.plant_path == CONFIG_DIR / "plant.toml"
    assert setup.bus.dbc_path == CONFIG_DIR / "rig.dbc"
