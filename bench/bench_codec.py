"""Benchmark of the hot-path codec: encode + E2E protect, and E2E check + decode.

Targets: about 2 us per frame for encode + CRC, about 1 us for decode + check.
Prints medians over repeated batches (per frame, in microseconds, the cost of an empty
call subtracted), with cantools for comparison.

Run: .venv/bin/python bench/bench_codec.py [--batches N] [--per-batch M]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import cantools

from roller_rig.drivers.codec import Codec, FrameCodec
from roller_rig.drivers.dbc import DEFAULT_DBC
from roller_rig.drivers.e2e import E2EReceiver, E2ESender, E2EStatus


def _median_us(call: Callable[[], object], batches: int, per_batch: int) -> float:
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(per_batch):
            call()
        samples.append((time.perf_counter_ns() - t0) / per_batch / 1000.0)
    return statistics.median(samples)


def _cases(f: FrameCodec, msg: Any) -> list[Callable[[], object]]:
    """The six measured operations on frame ``f`` (cantools message ``msg``)."""
    tx = E2ESender(f)
    rx = E2EReceiver(f, timeout=1e9)
    buf = bytearray(f.length)
    vals = []
    for s in f.payload_signals:
        v = s.minimum + 0.37 * (s.maximum - s.minimum)
        vals.append(float(round(v)) if s.scale == 1 else v)
    frames = []
    for _ in range(16):  # one frame per counter value, so every check is OK
        tx.encode_into(buf, vals)
        frames.append(bytes(buf))
    rx.check(frames[15], 0.0)
    rx.check(frames[0], 0.0)
    state = [0]
    data = frames[0]
    full = f.decode_dict(data)
    ok = E2EStatus.OK

    def chk_dec() -> object:
        i = state[0] = (state[0] + 1) & 15
        d = frames[i]
        return f.decode(d) if rx.check(d, 0.0) is ok else None

    return [
        lambda: tx.encode_into(buf, vals),
        chk_dec,
        lambda: f.encode_payload_into(buf, vals),
        lambda: f.decode(data),
        lambda: msg.encode(full, strict=True),
        lambda: msg.decode(data),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", type=int, default=15)
    ap.add_argument("--per-batch", type=int, default=2000)
    args = ap.parse_args()
    w = sys.stdout.write
    codec = Codec.from_file()
    db = cantools.database.load_file(str(DEFAULT_DBC))
    base = _median_us(lambda: None, args.batches, args.per_batch)
    w(f"empty call (subtracted below): {base:.3f} us\n")
    head = ("enc+crc", "chk+dec", "enc", "dec", "ct enc", "ct dec")
    w(f"{'frame':<16}" + "".join(f"{h:>9}" for h in head) + "\n")
    for name in ("TORQUE_CMD", "LASER_F", "MOTOR_FR", "PLANT_STATUS"):
        cases = _cases(codec.frame(name), db.get_message_by_name(name))
        r = [_median_us(c, args.batches, args.per_batch) - base for c in cases]
        w(f"{name:<16}" + "".join(f"{x:>9.2f}" for x in r) + "\n")
    w("(us per frame, medians; ct = cantools strict encode / decode)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
