"""The daemon's configuration: rig.toml, its component files and overrides (docs/daemon.md).

``config/rig.toml`` names the component files and holds the daemon's and the operator
interface's own tables; :func:`load_rig_config` loads all of it, applies
``section.key=value`` overrides and returns one frozen :class:`RigConfig`.
:func:`load_operator_config` reads only the ``[operator]`` table (for ``rig ctl``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roller_rig.control.cascade import ControllerParams, params_from_document
from roller_rig.drivers.registry import BusConfig, bus_config_from_table
from roller_rig.drivers.zenoh_session import ZenohSessionConfig
from roller_rig.rig.config import (
    CONFIG_DIR,
    apply_overrides,
    bounded,
    config_file,
    from_table,
    load_toml,
)
from roller_rig.rig.daemon.safety import SafetyConfig, safety_config_from_doc
from roller_rig.rig.errors import ConfigError
from roller_rig.rig.recording.recorder import RecorderConfig
from roller_rig.rig.runtime.rt import LoopConfig, describe, loop_config_from_doc

DEFAULT_RIG_TOML = CONFIG_DIR / "rig.toml"
"""The daemon's default top-level configuration file."""

RIG_SECTIONS = ("files", "daemon", "operator")
"""Tables of rig.toml itself."""
COMPONENT_SECTIONS = {
    "loop": "loop",
    "safety": "safety",
    "controller": "control",
    "bus": "bus",
    "recorder": "recorder",
}
"""Override section -> the [files] key of the component file whose table it is."""


@dataclass(frozen=True, slots=True)
class FilesConfig:
    """``[files]``: the component configuration files, relative to the folder of the
    rig.toml that names them unless absolute."""

    loop: str = bounded(default="loop.toml")
    safety: str = bounded(default="safety.toml")
    control: str = bounded(default="control.toml")
    bus: str = bounded(default="bus.toml")
    recorder: str = bounded(default="recorder.toml")

    def path(self, key: str, source: Path = DEFAULT_RIG_TOML) -> Path:
        """The file of component ``key`` (a field name) named in rig.toml ``source``
        (:func:`rig.config.config_file`: a missing file is a ConfigError)."""
        return config_file(getattr(self, key), source, f"[files] {key}")


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    """``[daemon]``: the cycle's own settings.

    health_decimation: cycles between bus-health snapshots on the loop thread [cycles].
    timing_decimation: cycles between /loop/timing records (1 = every cycle) [cycles].
    """

    health_decimation: int = bounded(ge=1, le=1_000_000, unit="cycles", default=100)
    timing_decimation: int = bounded(ge=1, le=1_000_000, unit="cycles", default=1)


@dataclass(frozen=True, slots=True)
class OperatorConfig:
    """``[operator]``: the zenoh operator interface (rig/daemon/operator.py, docs/operator.md).

    key_prefix: prefix of every operator key expression.
    telemetry_rate_hz: rate of the state/torque/reference telemetry [Hz].
    loop_stats_period_s: period of the loop statistics and warning checks [s].
    heartbeat_period_s: period of the application heartbeat [s].
    y_ref_limit_m: largest accepted |y_ref| per bridge [m].
    y_ref_rate_m_s: slew-rate limit of the reference applied in the loop [m/s].
    command_timeout_s: longest wait for the loop's decision on a command [s].
    poll_interval_s: the operator thread's poll period [s].
    stop_poll_s: how often the stop answerer looks for the loop's decision on an estop
        or quickstop [s].
    max_payload_bytes: largest command payload read [B]; larger ones are refused unread.
    max_json_depth: deepest bracket nesting of a payload, checked before parsing.
    max_number_digits: most digits in one run of a payload (a number), checked before
        parsing.
    max_tag_length: longest recording tag [characters].
    rate_limit_per_s: commands (and status queries) per second each sender may send on
        average [1/s]; estop and quickstop are never limited.
    rate_limit_burst: commands a sender may send at once before the rate applies.
    rate_limit_senders: senders with a bucket of their own; beyond, new senders share one.
    max_waiting: loop commands (and, separately, status queries) waiting for an answer;
        more are refused as busy.
    estop_reset_hold_s: a reset sent this soon after an estop request is refused, so a
        reset (or a script's reset-enable) in flight when the estop was pressed cannot
        undo it [s].
    zenoh: the operator interface's own zenoh session (the daemon's side: role
        "daemon"; TLS with mutual authentication and access control by default,
        docs/security.md).
    """

    key_prefix: str = bounded(default="rig/daemon")
    telemetry_rate_hz: float = bounded(gt=0.0, le=1000.0, unit="Hz", default=20.0)
    loop_stats_period_s: float = bounded(gt=0.0, le=3600.0, unit="s", default=1.0)
    heartbeat_period_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.1)
    y_ref_limit_m: float = bounded(gt=0.0, le=0.032, unit="m", default=0.003)
    y_ref_rate_m_s: float = bounded(gt=0.0, le=10.0, unit="m/s", default=0.020)
    command_timeout_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.5)
    poll_interval_s: float = bounded(gt=0.0, le=0.1, unit="s", default=0.002)
    stop_poll_s: float = bounded(gt=0.0, le=0.01, unit="s", default=2e-4)
    max_payload_bytes: int = bounded(ge=64, le=65536, unit="B", default=1024)
    max_json_depth: int = bounded(ge=1, le=64, default=4)
    max_number_digits: int = bounded(ge=1, le=400, default=32)
    max_tag_length: int = bounded(ge=1, le=200, unit="characters", default=64)
    rate_limit_per_s: float = bounded(gt=0.0, le=100_000.0, unit="1/s", default=20.0)
    rate_limit_burst: int = bounded(ge=1, le=100_000, default=40)
    rate_limit_senders: int = bounded(ge=1, le=100_000, default=256)
    max_waiting: int = bounded(ge=1, le=100_000, default=64)
    estop_reset_hold_s: float = bounded(ge=0.0, le=60.0, unit="s", default=1.0)
    zenoh: ZenohSessionConfig = dataclasses.field(
        default_factory=lambda: ZenohSessionConfig(listen=("tls/127.0.0.1:7470",))
    )

    def __post_init__(self) -> None:
        p = self.key_prefix
        if not p or p.startswith("/") or p.endswith("/") or any(c in p for c in "*$?#"):
            raise ValueError(
                f"key_prefix {p!r} must be a plain key expression like 'rig/daemon' "
                "(no leading or trailing '/', no wildcards)"
            )

    def key(self, suffix: str) -> str:
        """The key expression ``<key_prefix>/<suffix>``."""
        return f"{self.key_prefix}/{suffix}"


@dataclass(frozen=True)
class RigConfig:
    """Everything the daemon runs with, resolved once at start-up.

    path: the rig.toml read; sources: component name -> file read.
    """

    path: Path
    files: FilesConfig
    daemon: DaemonConfig
    operator: OperatorConfig
    loop: LoopConfig
    safety: SafetyConfig
    controller: ControllerParams
    bus: BusConfig
    recorder: RecorderConfig
    sources: Mapping[str, str]
    overrides: tuple[str, ...] = ()

    def document(self) -> dict[str, Any]:
        """The resolved configuration as one JSON-able document (for recordings, status)."""
        controller = {
            f.name: getattr(self.controller, f.name)
            for f in dataclasses.fields(self.controller)
            if f.init
        }
        return {
            "rig": {
                "path": str(self.path),
                "sources": dict(self.sources),
                "overrides": list(self.overrides),
                "files": dataclasses.asdict(self.files),
                "daemon": dataclasses.asdict(self.daemon),
                "operator": dataclasses.asdict(self.operator),
            },
            "loop": describe(self.loop),
            "safety": dataclasses.asdict(self.safety),
            "controller": controller,
            "bus": dataclasses.asdict(self.bus),
            "recorder": dataclasses.asdict(self.recorder),
        }


def load_rig_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> RigConfig:
    """Load rig.toml (default config/rig.toml), its component files and the overrides.

    ``overrides`` are ``section.key=value`` strings (values parsed as TOML); the section
    is one of rig.toml's tables (files, daemon, operator) or a component table (loop,
    safety, controller, bus, recorder). Overrides of [files] are applied before the
    component files are read. Every problem is a :class:`ConfigError` naming the file,
    the key and the value.
    """
    p = Path(path) if path is not None else DEFAULT_RIG_TOML
    doc = load_toml(p)
    unknown = sorted(set(doc) - set(RIG_SECTIONS))
    if unknown:
        raise ConfigError(
            f"{p}: unknown table(s) {', '.join(map(repr, unknown))}; "
            f"expected {', '.join(RIG_SECTIONS)}"
        )
    rig_over: list[str] = []
    comp_over: list[str] = []
    for item in overrides:
        section = item.split("=", 1)[0].strip().split(".", 1)[0]
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        if section in RIG_SECTIONS:
            rig_over.append(item)
        elif section in COMPONENT_SECTIONS:
            comp_over.append(item)
        else:
            known = ", ".join((*RIG_SECTIONS, *COMPONENT_SECTIONS))
            raise ConfigError(f"override {item!r}: unknown section {section!r}; known: {known}")
    doc = apply_overrides(doc, rig_over)
    where = str(p)
    files = from_table(FilesConfig, doc.get("files", {}), f"{where} [files]")
    daemon = from_table(DaemonConfig, doc.get("daemon", {}), f"{where} [daemon]")
    operator = from_table(OperatorConfig, doc.get("operator", {}), f"{where} [operator]")

    comp: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for section, key in COMPONENT_SECTIONS.items():
        fp = files.path(key, p)
        cdoc = load_toml(fp)
        if section not in cdoc:
            raise ConfigError(f"{fp}: missing table [{section}]")
        comp[section] = cdoc[section]
        sources[section] = str(fp)
    comp = apply_overrides(comp, comp_over)

    def src(section: str) -> str:
        return f"{sources[section]} [{section}]"

    loop = loop_config_from_doc(comp, src("loop"))
    safety = safety_config_from_doc(comp, src("safety"))
    controller = params_from_document({"controller": comp["controller"]}, sources["controller"])
    bus = bus_config_from_table(comp["bus"], Path(sources["bus"]), src("bus"))
    recorder = from_table(RecorderConfig, comp["recorder"], src("recorder"))
    if not math.isclose(controller.f_s, loop.rate_hz, rel_tol=1e-9):
        raise ConfigError(
            f"controller.f_s = {controller.f_s!r} Hz ({sources['controller']}) differs from "
            f"loop.rate_hz = {loop.rate_hz!r} Hz ({sources['loop']}): the discrete controller "
            "must run at the loop's rate"
        )
    return RigConfig(
        path=p,
        files=files,
        daemon=daemon,
        operator=operator,
        loop=loop,
        safety=safety,
        controller=controller,
        bus=bus,
        recorder=recorder,
        sources=sources,
        overrides=tuple(overrides),
    )


def load_operator_config(
    path: str | Path | None = None, overrides: Sequence[str] = ()
) -> OperatorConfig:
    """Only the ``[operator]`` table of rig.toml (for ``rig ctl``), with ``operator.*``
    overrides; other overrides are refused."""
    p = Path(path) if path is not None else DEFAULT_RIG_TOML
    bad = [o for o in overrides if not o.strip().startswith("operator.")]
    if bad:
        raise ConfigError(f"override(s) {', '.join(map(repr, bad))}: only operator.* applies here")
    doc = apply_overrides(load_toml(p), overrides)
    return from_table(OperatorConfig, doc.get("operator", {}), f"{p} [operator]")
