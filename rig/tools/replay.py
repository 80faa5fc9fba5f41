"""Controller replay: re-run the controller on a recording (``rig replay LOG.mcap``).

docs/logging.md "Replay". The daemon records, every cycle, the controller's inputs and
outputs in one fixed-layout message (:class:`~rig.daemon.channels.Cycle`, ``/ctrl/cycle``,
the catalogue rig/daemon/channels.py; the whole topic decodes in one numpy call). Recordings without
that channel (older ones) are read from the channels that carry the same values,
every cycle with the same log time (:data:`COLUMNS` names their topics and fields):

* :class:`~rig.daemon.channels.Laser`: the measurement given to the controller;
* :class:`~rig.daemon.channels.Reference`: the reference after the slew limit;
* :class:`~rig.daemon.channels.Safety`: the enable flag (controller_active);
* :class:`~rig.daemon.channels.Torque`: the torque sent (the controller's output, zero
  while inactive) and the safety limit given to the controller;
* :class:`~rig.daemon.channels.Cascade`: the controller's internals per bridge
  (integrator, filtered yaw rate, validity), used to reconstruct the state of a log
  that starts mid-run.

:func:`load_replay_log` joins these on their log time (one row per cycle) and reads the
controller parameters from the resolved configuration inside the log (attachment
``config.json``). :func:`replay` steps control/cascade.py ``step`` cycle by cycle over
the rows and compares the torques with the logged ones using ``==``: the controller is
deterministic bit for bit and JSON round-trips floats exactly, so with the log's own
parameters the difference is exactly zero.

The controller state at the start of the log:

* if the log starts at the daemon's start, the state was :data:`RESET_STATE`; this is
  recognised by replaying the first cycles (up to the first cycle in which both bridges
  had a valid measurement) from the reset state with the log's parameters: if the
  replayed internals (torque, integrator, filtered yaw rate, validity) equal the logged
  ones exactly, the replay starts from the reset state at the first cycle;
* otherwise (a recording started by the operator mid-run) the state is reconstructed
  at the first cycle j in which both bridges were valid: ``psi_prev`` = psi[j],
  ``derivative`` = the logged filtered yaw rate of cycle j, ``enabled`` = the enable
  flag of cycle j, ``primed`` = true and ``integrator`` = the integrator logged in
  cycle j+1 (the value the controller carried into it whenever the value matters: it
  is used only when cycles j and j+1 are both enabled and valid, and then logged as
  it is). The comparison starts at cycle j+1; the cycles before are reported as
  excluded.

A cycle missing from some of the five channels (the recorder dropped a message: its
queue was full) breaks the chain of states; the replay then re-seeds the state from
the log in the same way after the gap and excludes the cycles in between.

Playing the recorded frames onto a bus (``rig replay LOG.mcap --to-bus``) is
rig/tools/playback.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from roller_rig.control.cascade import (
    RESET_STATE,
    BridgeState,
    CascadeState,
    ControllerParams,
    bridge_sample,
    params_from_document,
    step_bridge,
)
from roller_rig.rig.daemon.channels import Cascade, Cycle, Laser, Reference, Safety, Torque
from roller_rig.rig.errors import ConfigError, LogFormatError
from roller_rig.rig.recording import reader as logread
from roller_rig.rig.recording.catalogue import RecordChannel
from roller_rig.rig.recording.recorder import Field

_SOURCES: dict[str, tuple[type[RecordChannel], Field, Field]] = {
    "y_f": (Laser, Laser.y_f, Cycle.y_f),
    "psi_f": (Laser, Laser.psi_f, Cycle.psi_f),
    "y_r": (Laser, Laser.y_r, Cycle.y_r),
    "psi_r": (Laser, Laser.psi_r, Cycle.psi_r),
    "y_ref_f": (Reference, Reference.y_ref_f, Cycle.y_ref_f),
    "y_ref_r": (Reference, Reference.y_ref_r, Cycle.y_ref_r),
    "enabled": (Safety, Safety.controller_active, Cycle.controller_active),
    "tau_f": (Torque, Torque.tau_f, Cycle.tau_f),
    "tau_r": (Torque, Torque.tau_r, Cycle.tau_r),
    "torque_limit": (Torque, Torque.torque_limit, Cycle.torque_limit),
    "integrator_f": (Cascade, Cascade.integrator_f, Cycle.integrator_f),
    "derivative_f": (Cascade, Cascade.derivative_f, Cycle.derivative_f),
    "valid_f": (Cascade, Cascade.valid_f, Cycle.valid_f),
    "integrator_r": (Cascade, Cascade.integrator_r, Cycle.integrator_r),
    "derivative_r": (Cascade, Cascade.derivative_r, Cycle.derivative_r),
    "valid_r": (Cascade, Cascade.valid_r, Cycle.valid_r),
}
"""The per-cycle arrays of :class:`ReplayLog`: the daemon's channel and field each is
read from in a recording without :class:`Cycle`, and the field of :class:`Cycle` that
carries the same value."""


def _kind(f: Field) -> str:
    return "bool" if f.type == "boolean" else "float"


COLUMNS: dict[str, dict[str, str]] = {
    ch.topic: {f.name: _kind(f) for c, f, _ in _SOURCES.values() if c is ch}
    for ch, _, _ in _SOURCES.values()
}
"""Topic -> the fields replay needs in a recording without :class:`Cycle`, as
:func:`load_replay_log` asks rig.logread.scan_log for them: flags as bool, the rest as
float64 (JSON null: NaN)."""

CYCLE_COLUMNS: dict[str, dict[str, str]] = {
    Cycle.topic: {c.name: _kind(c) for _, _, c in _SOURCES.values()}
}
"""The same values from the fixed-layout channel :class:`Cycle`."""


Array = npt.NDArray[np.float64]


# ---------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class ReplayLog:
    """A recording's controller inputs and outputs, one row per cycle.

    t_ns: log time of each cycle [ns] (Unix epoch in recordings with the epoch time base,
        the daemon's monotonic deadline in older ones).
    y_f, psi_f, y_r, psi_r: measurement [m, rad] (NaN where the log has null).
    y_ref_f, y_ref_r: reference after the slew limit [m].
    torque_limit: the safety torque limit [N m]; enabled: the controller's enable flag.
    tau_f, tau_r: the logged torque commands [N m].
    integrator_f/_r [rad], derivative_f/_r [rad/s], valid_f/_r: logged internals.
    gap_before: True where one or more cycles are missing before this row (from
        /ctrl/cycle: a step of more than 1.5 median periods; from the older channels: a
        message of this cycle or of one before it is in some of the channels but not all).
    params: the controller parameters of the recording (its resolved configuration).
    config: the resolved configuration document stored in the log.
    path: the file; dropped: the recorder's queue drops (None if unknown).
    """

    path: str
    t_ns: npt.NDArray[np.int64]
    y_f: Array
    psi_f: Array
    y_r: Array
    psi_r: Array
    y_ref_f: Array
    y_ref_r: Array
    torque_limit: Array
    enabled: npt.NDArray[np.bool_]
    tau_f: Array
    tau_r: Array
    integrator_f: Array
    derivative_f: Array
    valid_f: npt.NDArray[np.bool_]
    integrator_r: Array
    derivative_r: Array
    valid_r: npt.NDArray[np.bool_]
    gap_before: npt.NDArray[np.bool_]
    params: ControllerParams
    config: dict[str, Any]
    dropped: int | None

    @property
    def cycles(self) -> int:
        """Number of rows (cycles present in every needed channel)."""
        return int(self.t_ns.size)

    @property
    def duration_s(self) -> float:
        """Log time from the first to the last cycle [s]."""
        return float(self.t_ns[-1] - self.t_ns[0]) * 1e-9 if self.cycles else 0.0


def params_from_log_config(config: dict[str, Any], where: str) -> ControllerParams:
    """The controller parameters from a resolved configuration document (its
    ``controller`` table, as rig/daemon.py RigConfig.document() writes it)."""
    table = config.get("controller")
    if not isinstance(table, dict):
        raise LogFormatError(f"{where}: the stored configuration has no 'controller' table")
    try:
        return params_from_document({"controller": dict(table)}, f"{where} config.json")
    except ConfigError as exc:
        raise LogFormatError(str(exc)) from exc


def load_replay_log(path: str | Path) -> ReplayLog:
    """Read what :func:`replay` needs from a recording (works on killed recordings).

    Raises :class:`LogFormatError` naming the missing channel(s), field or attachment.
    """
    p = Path(path)
    # the fixed-layout channel (a complete file: through its indexes, that topic only)
    scan = logread.scan_log(p, columns=CYCLE_COLUMNS)
    if any(c.topic == Cycle.topic for c in scan.info.channels):
        _check_channels(p, scan.info, CYCLE_COLUMNS)
        cycle = scan.columns[Cycle.topic]
        t_ns = _increasing(p, Cycle.topic, cycle.t_ns)
        # a dropped message is a whole missing cycle: a step of more than 1.5 periods
        dt = np.diff(t_ns)
        gap = np.zeros(t_ns.size, dtype=bool)
        if dt.size:
            gap[1:] = dt > 1.5 * float(np.median(dt))
        rows = {name: cycle.values[c.name] for name, (_, _, c) in _SOURCES.items()}
    else:
        # an older recording: one channel per kind, every cycle at the same log time
        scan = logread.scan_log(p, columns=COLUMNS)
        _check_channels(p, scan.info, COLUMNS)
        t_ns, gap, picked = _join(p, scan.columns)
        rows = {
            name: scan.columns[ch.topic].values[f.name][picked[ch.topic]]
            for name, (ch, f, _) in _SOURCES.items()
        }
    config = log_config(p, scan)
    return ReplayLog(
        path=str(p),
        t_ns=t_ns,
        gap_before=gap,
        params=params_from_log_config(config, str(p)),
        config=config,
        dropped=scan.info.drops,
        **rows,
    )


def _check_channels(p: Path, info: logread.LogInfo, required: Mapping[str, Any]) -> None:
    """Every topic of ``required`` is in the recording, has the fields ``required``
    names and holds a message."""
    topics = {c.topic: c for c in info.channels}
    missing = [t for t in required if t not in topics]
    if missing:
        raise LogFormatError(
            f"{p}: cannot replay the controller: missing channel(s) {', '.join(missing)} "
            f"(the daemon records them every cycle; this log has "
            f"{', '.join(sorted(topics)) or 'no channels'})"
        )
    for topic, names in required.items():
        absent = [f for f in names if f not in topics[topic].fields]
        if absent:
            raise LogFormatError(f"{p}: channel {topic} has no field(s) {', '.join(absent)}")
    empty = [t for t in required if topics[t].count == 0]
    if empty:
        raise LogFormatError(f"{p}: channel(s) {', '.join(empty)} hold no message")


def log_config(p: str | Path, scan: logread.LogScan) -> dict[str, Any]:
    """The resolved configuration stored in the recording (attachment config.json)."""
    raw = scan.attachments.get("config.json")
    if raw is None:
        raise LogFormatError(
            f"{p}: no attachment 'config.json'; attachments are "
            f"{', '.join(scan.attachments) or 'none'}"
        )
    try:
        config = json.loads(raw)
    except ValueError as exc:
        raise LogFormatError(f"{p}: attachment config.json is not JSON: {exc}") from exc
    if not isinstance(config, dict):
        raise LogFormatError(f"{p}: attachment config.json is not a JSON object")
    return config


def _increasing(path: Path, topic: str, t_ns: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """``t_ns``, checked to hold one message per cycle in order."""
    if t_ns.size > 1 and np.any(np.diff(t_ns) <= 0):
        raise LogFormatError(
            f"{path}: channel {topic} has more than one message per cycle or is out of "
            "order; replay needs one message per cycle"
        )
    return t_ns


def _join(
    path: Path, columns: dict[str, logread.TopicColumns]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_], dict[str, npt.NDArray[np.intp]]]:
    """The log times present in every channel of :data:`COLUMNS`, whether a cycle is
    missing before each, and per channel the index of each of those times."""
    times = {t: _increasing(path, t, columns[t].t_ns) for t in COLUMNS}
    union = np.unique(np.concatenate(list(times.values())))
    common = union
    for tt in times.values():
        common = np.intersect1d(common, tt, assume_unique=True)
    if common.size == 0:
        raise LogFormatError(f"{path}: no cycle is present in every channel {', '.join(COLUMNS)}")
    # A gap before row i: some cycle between row i-1 and row i is in the union only.
    pos = np.searchsorted(union, common)
    gap = np.zeros(common.size, dtype=bool)
    gap[1:] = np.diff(pos) > 1
    return common, gap, {t: np.searchsorted(tt, common) for t, tt in times.items()}


# ---------------------------------------------------------------------------- replay
@dataclass(frozen=True)
class BridgeDiff:
    """Replayed minus logged torque of one bridge over the compared cycles.

    max_abs [N m], rms [N m], first_diverging: row index of the first cycle whose
    torques differ (``!=``), None if none; differing: how many cycles differ.
    """

    max_abs: float
    rms: float
    first_diverging: int | None
    differing: int


@dataclass(frozen=True)
class ReplayResult:
    """The outcome of :func:`replay`.

    tau_f, tau_r: replayed torques per row [N m] (NaN on excluded rows).
    compared: True on the rows compared with the log.
    start: "reset" (replayed from the reset state at row 0) or "reconstructed" (state
        rebuilt from the log's internals at row ``start_row`` - 1).
    start_row: the first compared row; segments: the (first, end) rows of each
        stretch replayed without a break.
    front, rear: the differences per bridge. wall_s: time spent stepping [s].
    """

    log: ReplayLog
    params: ControllerParams
    tau_f: Array
    tau_r: Array
    compared: npt.NDArray[np.bool_]
    start: str
    start_row: int
    segments: tuple[tuple[int, int], ...]
    front: BridgeDiff
    rear: BridgeDiff
    wall_s: float

    @property
    def exact(self) -> bool:
        """True when every compared torque equals the logged one (``==``)."""
        return self.front.differing == 0 and self.rear.differing == 0

    @property
    def first_diverging(self) -> int | None:
        """Row of the first cycle where either bridge differs (None if none)."""
        rows = [r for r in (self.front.first_diverging, self.rear.first_diverging) if r is not None]
        return min(rows) if rows else None

    @property
    def n_compared(self) -> int:
        return int(self.compared.sum())

    def summary(self) -> str:
        """One line: compared cycles, start, max abs / RMS per bridge, first divergence."""
        k = self.first_diverging
        where = "none"
        if k is not None:
            where = (
                f"cycle {k} (t = {self.time_s(k):.6f} s: logged tau_f {self.log.tau_f[k]!r} "
                f"tau_r {self.log.tau_r[k]!r}, replayed {self.tau_f[k]!r} {self.tau_r[k]!r})"
            )
        return (
            f"{self.n_compared} of {self.log.cycles} cycles compared (start: {self.start}"
            f" at cycle {self.start_row}); tau_f max |diff| {self.front.max_abs:.3g} N m, "
            f"RMS {self.front.rms:.3g} N m; tau_r max |diff| {self.rear.max_abs:.3g} N m, "
            f"RMS {self.rear.rms:.3g} N m; first diverging: {where}"
        )

    def time_s(self, row: int) -> float:
        """Time of ``row`` since the log's first cycle [s]."""
        return float(self.log.t_ns[row] - self.log.t_ns[0]) * 1e-9

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able report (no per-cycle arrays)."""

        return {
            "log": self.log.path,
            "cycles": self.log.cycles,
            "duration_s": self.log.duration_s,
            "compared": self.n_compared,
            "start": self.start,
            "start_cycle": self.start_row,
            "segments": [list(s) for s in self.segments],
            "exact": self.exact,
            "first_diverging_cycle": self.first_diverging,
            "first_diverging_t_s": (
                None if self.first_diverging is None else self.time_s(self.first_diverging)
            ),
            "tau_f": dataclasses.asdict(self.front),
            "tau_r": dataclasses.asdict(self.rear),
            "params": {
                f.name: getattr(self.params, f.name)
                for f in dataclasses.fields(self.params)
                if f.init
            },
            "recorder_dropped": self.log.dropped,
            "replay_wall_s": self.wall_s,
        }


def _segments(log: ReplayLog) -> list[tuple[int, int]]:
    """Stretches of consecutive rows without a gap: [(first, end), ...]."""
    starts = [0, *(int(i) for i in np.flatnonzero(log.gap_before))]
    ends = [*starts[1:], log.cycles]
    return list(zip(starts, ends, strict=True))


def _first_valid(log: ReplayLog, first: int, end: int) -> int | None:
    both = log.valid_f[first:end] & log.valid_r[first:end]
    idx = np.flatnonzero(both)
    return first + int(idx[0]) if idx.size else None


def reconstruct_state(log: ReplayLog, j: int) -> CascadeState:
    """The controller state after row ``j`` (both bridges valid there) and before row
    j+1, from the logged internals (module docstring); needs row j+1."""
    en = bool(log.enabled[j])
    front = BridgeState(
        float(log.integrator_f[j + 1]), float(log.psi_f[j]), float(log.derivative_f[j]), en, True
    )
    rear = BridgeState(
        float(log.integrator_r[j + 1]), float(log.psi_r[j]), float(log.derivative_r[j]), en, True
    )
    return CascadeState(front, rear)


def _starts_at_reset(
    log: ReplayLog, end: int, tau_f: list[float] | None = None, tau_r: list[float] | None = None
) -> CascadeState | None:
    """The state after replaying rows 0..end-1 from the reset state with the log's
    parameters if that reproduces the logged torques and internals exactly, else None.
    The replayed torques are written to ``tau_f``/``tau_r`` when given (they are what
    :func:`_run` would compute for these rows with the log's parameters)."""
    p = log.params
    cols = _inputs(log, 0, end)
    logged = (log.tau_f, log.tau_r, log.valid_f, log.valid_r)
    internals = (log.integrator_f, log.integrator_r, log.derivative_f, log.derivative_r)
    want = [a[:end].tolist() for a in (*logged, *internals)]
    sf, sr = RESET_STATE.front, RESET_STATE.rear
    bridge = step_bridge
    for k, (yf, pf, yr, pr, rf, rr, lim, en, tf, tr, vf, vr, i_f, i_r, d_f, d_r) in enumerate(
        zip(*cols, *want, strict=True)
    ):
        sf, f = bridge(p, sf, yf, pf, rf, lim, en)
        sr, r = bridge(p, sr, yr, pr, rr, lim, en)
        if not (
            f.tau == tf
            and r.tau == tr
            and f.valid == vf
            and r.valid == vr
            and _same(f.integrator, i_f)
            and _same(r.integrator, i_r)
            and _same(f.derivative, d_f)
            and _same(r.derivative, d_r)
        ):
            return None
        if tau_f is not None and tau_r is not None:
            tau_f[k] = f.tau
            tau_r[k] = r.tau
    return CascadeState(sf, sr)


def _same(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)


def _inputs(log: ReplayLog, first: int, end: int) -> list[list[Any]]:
    """The controller's inputs of rows first..end-1 as Python floats and bools:
    y_f, psi_f, y_r, psi_r, y_ref_f, y_ref_r, torque_limit, enabled."""
    columns = (
        log.y_f,
        log.psi_f,
        log.y_r,
        log.psi_r,
        log.y_ref_f,
        log.y_ref_r,
        log.torque_limit,
        log.enabled,
    )
    return [a[first:end].tolist() for a in columns]


def _run(
    p: ControllerParams,
    s: CascadeState,
    log: ReplayLog,
    first: int,
    end: int,
    tau_f: list[float],
    tau_r: list[float],
) -> None:
    """Step the controller over rows first..end-1, writing the torques in place.

    control/cascade.py ``step`` is ``step_bridge`` on each bridge with the shared
    torque limit and enable flag, its command the two bridges' ``tau``, and
    ``step_bridge`` is :func:`bridge_sample` wrapped in the state and output records;
    calling ``bridge_sample`` directly gives the same floats without building those
    records or the per-cycle measurement and reference (tests/test_replay.py checks
    the torques against ``step``)."""
    sample = bridge_sample
    af, bf, cf, df, ef = s.front
    ar, br, cr, dr, er = s.rear
    k = first
    for yf, pf, yr, pr, rf, rr, lim, en in zip(*_inputs(log, first, end), strict=True):
        (af, bf, cf, df, ef, tf, _, _, _, _, _, _), _ = sample(
            p, af, bf, cf, df, ef, yf, pf, rf, lim, en
        )
        (ar, br, cr, dr, er, tr, _, _, _, _, _, _), _ = sample(
            p, ar, br, cr, dr, er, yr, pr, rr, lim, en
        )
        tau_f[k] = tf
        tau_r[k] = tr
        k += 1


def _diff(got: Array, want: Array, mask: npt.NDArray[np.bool_]) -> BridgeDiff:
    d = np.where(mask, got - want, 0.0)
    differs = mask & (got != want)
    n = int(mask.sum())
    idx = np.flatnonzero(differs)
    return BridgeDiff(
        max_abs=float(np.max(np.abs(d))) if n else 0.0,
        rms=float(np.sqrt(np.sum(d * d) / n)) if n else 0.0,
        first_diverging=int(idx[0]) if idx.size else None,
        differing=int(idx.size),
    )


def replay(log: ReplayLog, params: ControllerParams | None = None) -> ReplayResult:
    """Re-run the controller over ``log`` with ``params`` (default: the log's own) and
    compare the torques with the logged ones. How the start state is found and how gaps
    are handled: module docstring. Raises :class:`LogFormatError` when no stretch of the
    log has a valid cycle followed by another (nothing can be replayed)."""
    p = params if params is not None else log.params
    n = log.cycles
    tau_f = [math.nan] * n
    tau_r = [math.nan] * n
    compared = np.zeros(n, dtype=bool)
    start = ""
    start_row = -1
    done: list[tuple[int, int]] = []
    t0 = time.perf_counter()
    for i, (first, end) in enumerate(_segments(log)):
        j = _first_valid(log, first, end)
        seeded = None
        own = p == log.params
        upto = end if j is None else j + 1
        if i == 0:
            # With the log's own parameters the check's replayed rows are kept, not re-run.
            seeded = _starts_at_reset(log, upto, tau_f if own else None, tau_r if own else None)
        if seeded is not None:
            state, begin = (seeded, upto) if own else (RESET_STATE, 0)
            row = 0
            start = "reset"
        elif j is not None and j + 1 < end:
            state, begin = reconstruct_state(log, j), j + 1
            row = begin
            start = start or "reconstructed"
        else:
            continue
        _run(p, state, log, begin, end, tau_f, tau_r)
        compared[row:end] = True
        done.append((row, end))
        if start_row < 0:
            start_row = row
    wall = time.perf_counter() - t0
    if not done:
        raise LogFormatError(
            f"{log.path}: nothing to replay: no cycle with a valid measurement on both "
            "bridges followed by another cycle"
        )
    got_f = np.asarray(tau_f, dtype=np.float64)
    got_r = np.asarray(tau_r, dtype=np.float64)
    return ReplayResult(
        log=log,
        params=p,
        tau_f=got_f,
        tau_r=got_r,
        compared=compared,
        start=start,
        start_row=start_row,
        segments=tuple(done),
        front=_diff(got_f, log.tau_f, compared),
        rear=_diff(got_r, log.tau_r, compared),
        wall_s=wall,
    )


def plot_torques(results: Sequence[tuple[str, ReplayResult]], path: str | Path) -> None:
    """Plot the logged torques and each replay's torques over time (one panel per bridge)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = results[0][1].log
    t = (log.t_ns - log.t_ns[0]) * 1e-9
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
    for ax, name, logged, bridge in (
        (axes[0], Torque.tau_f.name, log.tau_f, 0),
        (axes[1], Torque.tau_r.name, log.tau_r, 1),
    ):
        ax.plot(t, logged, color="k", lw=1.5, label="logged")
        for label, res in results:
            ax.plot(t, res.tau_r if bridge else res.tau_f, lw=1.0, ls="--", label=label)
        ax.set_ylabel(f"{name} [N m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[1].set_xlabel("time since the log's first cycle [s]")
    fig.suptitle(f"replay of {Path(log.path).name}")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
