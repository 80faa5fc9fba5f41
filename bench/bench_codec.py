"""Benchmark of the hot-path codec: encode + E2E protect, and E2E check + decode.

Targets (issue 4): about 2 us per frame for encode + CRC, about 1 us for decode + check.
Prints medians over repeated batches (per frame, in microseconds), with cantools for
comparison. Run: .venv/bin/python bench/bench_codec.py [--batches N] [--per-batch M]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import cantools

from drivers.codec import Codec
from drivers.dbc import DEFAULT_DBC
from drivers.e2e import E2EReceiver, E2ESender


def _median_us(call: Callable[[], None], batches: int, per_batch: int) -> float:
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(per_batch):
            call()
        samples.append((time.perf_counter_ns() - t0) / per_batch / 1000.0)
    return statistics.median(samples)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", type=int, default=15)
    ap.add_argument("--per-batch", type=int, default=2000)
    args = ap.parse_args()
    codec = Codec.from_file()
    db = cantools.database.load_file(str(DEFAULT_DBC))

    def loop_overhead() -> None:
        pass

    base = _median_us(loop_overhead, args.batches, args.per_batch)
    print(f"empty call (subtracted below): {base:.3f} us")
    print(f"{'frame':<16}{'enc+crc':>9}{'chk+dec':>9}{'enc':>7}{'dec':>7}{'ct enc':>8}{'ct dec':>8}")
    for name in ("TORQUE_CMD", "LASER_F", "MOTOR_FR", "PLANT_STATUS"):
        f = codec.frame(name)
        tx = E2ESender(f)
        rx = E2EReceiver(f, timeout=1e9)
        buf = bytearray(f.length)
        vals = [0.0] * len(f.payload_signals)
        for k, s in enumerate(f.payload_signals):
            vals[k] = s.minimum + 0.37 * (s.maximum - s.minimum)
            if s.scale == 1:
                vals[k] = float(round(vals[k]))
        tx.encode_into(buf, vals)
        frames = []
        for _ in range(16):
            tx.encode_into(buf, vals)
            frames.append(bytes(buf))
        idx = [0]

        def enc_crc() -> None:
            tx.encode_into(buf, vals)

        def chk_dec() -> None:
            i = idx[0] = (idx[0] + 1) & 15
            d = frames[i]
            if rx.check(d, 0.0) == 0:
                f.decode(d)

        def enc() -> None:
            f.encode_payload_into(buf, vals)

        data = frames[0]

        def dec() -> None:
            f.decode(data)

        msg = db.get_message_by_name(name)
        full = f.decode_dict(data)

        def ct_enc() -> None:
            msg.encode(full, strict=True)

        def ct_dec() -> None:
            msg.decode(data)

        r = [
            _median_us(g, args.batches, args.per_batch) - base
            for g in (enc_crc, chk_dec, enc, dec, ct_enc, ct_dec)
        ]
        print(
            f"{name:<16}{r[0]:>9.2f}{r[1]:>9.2f}{r[2]:>7.2f}{r[3]:>7.2f}{r[4]:>8.2f}{r[5]:>8.2f}"
        )
    print("(us per frame, medians; ct = cantools; chk+dec includes the E2E counter check)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
