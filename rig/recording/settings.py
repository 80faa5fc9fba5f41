"""The recorder's settings: config/recorder.toml ``[recorder]``."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml
from roller_rig.rig.errors import ConfigError

TAG_RE: Final = re.compile(r"^[A-Za-z0-9_.-]+$")
"""What a recording tag may hold."""


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings, from config/recorder.toml ``[recorder]``."""

    enabled: bool = bounded(default=True)
    """Record from start-up in the main job and the daemon."""
    directory: str = bounded(default="recordings")
    """Directory of the recordings, relative to the working directory unless absolute."""
    file_name: str = bounded(default="%Y%m%d-%H%M%S-{tag}.mcap")
    """File name: strftime codes (local time at start) and ``{tag}``; must end in .mcap."""
    default_tag: str = bounded(default="run")
    """Tag used when start() is given none."""
    queue_capacity: int = bounded(ge=16, le=10_000_000, default=65536)
    """Messages the queue holds before push() drops."""
    chunk_size: int = bounded(ge=1024, le=64 * 1024 * 1024, unit="B", default=65536)
    """Uncompressed bytes after which a chunk is closed and flushed to the OS."""
    flush_interval_s: float = bounded(gt=0.0, le=60.0, unit="s", default=0.25)
    """Longest time a written message waits in an open chunk."""
    compression: str = bounded(choices=("zstd", "lz4", "none"), default="zstd")
    """Chunk compression (the mcap writer's public choice; zstd at the library's level)."""
    poll_interval_s: float = bounded(gt=0.0, le=0.1, unit="s", default=0.002)
    """The shipper thread's sleep when the queue is empty."""
    status_interval_s: float = bounded(gt=0.0, le=60.0, unit="s", default=1.0)
    """Period of the recorder status messages in the file."""
    fsync: bool = bounded(default=False)
    """fsync after every chunk (survives power loss, not only a process kill)."""
    loop_gap_after_s: float = bounded(ge=0.0, le=0.1, unit="s", default=3e-4)
    """With :meth:`Recorder.align_to_loop`: the shipper thread and the writer process
    work only from this long after a loop deadline (the
    cycle's read, update and write are done by then) ..."""
    loop_gap_before_s: float = bounded(ge=0.0, le=0.1, unit="s", default=3e-4)
    """... until this long before the next deadline (the loop wakes up to spin then)."""
    writer_nice: int = bounded(ge=0, le=19, default=10)
    """Nice value the writer process adds to its own (it yields the CPU to the loop
    and the plant simulator when they share a core)."""
    ship_batch: int = bounded(ge=1, le=1_000_000, default=4096)
    """Most messages the shipper thread pickles into one batch for the writer process."""

    def __post_init__(self) -> None:
        if not self.file_name.endswith(".mcap") or "/" in self.file_name:
            raise ValueError(f"file_name {self.file_name!r} must be a plain name ending in .mcap")
        if not TAG_RE.match(self.default_tag):
            raise ValueError(f"default_tag {self.default_tag!r} may hold only A-Z a-z 0-9 _ . -")
        if not self.directory:
            raise ValueError("directory must not be empty")


def load_recorder_config(path: str | Path | None = None) -> RecorderConfig:
    """Load ``[recorder]`` from ``path`` (default config/recorder.toml)."""
    p = Path(path) if path is not None else CONFIG_DIR / "recorder.toml"
    doc = load_toml(p)
    if "recorder" not in doc:
        raise ConfigError(f"{p}: missing table [recorder]")
    return from_table(RecorderConfig, doc["recorder"], f"{p} [recorder]")
