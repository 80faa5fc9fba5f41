"""Host-side unit tests of tests/vm/run_vcan.py (no VM is booted here)."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import pytest
import run_vcan as rv


def fake_module(path: Path, **info: str) -> Path:
    """A minimal ELF64 file with a .modinfo section, like a kernel module's."""
    modinfo = b"".join(f"{k}={v}".encode() + b"\0" for k, v in info.items())
    shstrtab = b"\0.modinfo\0.shstrtab\0"
    body_off = 64
    modinfo_off = body_off
    shstr_off = modinfo_off + len(modinfo)
    shoff = shstr_off + len(shstrtab)
    shoff += -shoff % 8
    header = bytearray(64)
    header[:6] = b"\x7fELF\x02\x01"
    struct.pack_into("<Q", header, 0x28, shoff)
    struct.pack_into("<HHH", header, 0x3A, 64, 3, 2)  # shentsize, shnum, shstrndx

    def sh(name: int, offset: int, size: int) -> bytes:
        return struct.pack("<IIQQQQIIQQ", name, 1, 0, 0, offset, size, 0, 0, 1, 0)

    data = bytes(header) + modinfo + shstrtab
    data += b"\0" * (shoff - len(data))
    data += bytes(64) + sh(1, modinfo_off, len(modinfo)) + sh(10, shstr_off, len(shstrtab))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_modinfo_and_load_order(tmp_path: Path) -> None:
    k = tmp_path / "kernel"
    fake_module(k / "net/can/can.ko", name="can", depends="")
    fake_module(k / "net/can/can-raw.ko", name="can_raw", depends="can")
    fake_module(k / "drivers/net/can/dev/can-dev.ko", name="can_dev", depends="")
    fake_module(k / "drivers/net/can/vcan.ko", name="vcan", depends="")
    fake_module(k / "drivers/virtio/virtio_pci.ko", depends="virtio_ring,virtio")
    fake_module(k / "drivers/virtio/virtio.ko", depends="virtio_ring")
    fake_module(k / "drivers/virtio/virtio_ring.ko", depends="")
    fake_module(k / "fs/9p/9p.ko", depends="9pnet,netfs")
    fake_module(k / "net/9p/9pnet.ko", depends="")
    (tmp_path / "modules.builtin").write_text("kernel/fs/netfs/netfs.ko\n")

    assert rv.modinfo(k / "net/can/can-raw.ko") == {"name": "can_raw", "depends": "can"}
    tree = rv.ModuleTree(tmp_path)
    assert tree.load_order(["can_raw", "can", "can_dev", "vcan"]) == [
        "can", "can_raw", "can_dev", "vcan",
    ]  # fmt: skip
    assert tree.load_order(["virtio_pci", "9p"]) == [
        "virtio_ring",
        "virtio",
        "virtio_pci",
        "9pnet",
        "9p",
    ]  # fmt: skip (netfs is built in)
    with pytest.raises(rv.VmError, match="kernel module nope"):
        tree.load_order(["nope"])


def test_truncated_module_is_a_clear_error(tmp_path: Path) -> None:
    path = fake_module(tmp_path / "x.ko", depends="")
    path.write_bytes(path.read_bytes()[:80])
    with pytest.raises(rv.VmError, match=r"cannot read its \.modinfo"):
        rv.modinfo(path)


def console_output(chunks: list[bytes]) -> tuple[bytes, rv.Console]:
    console = rv.Console(Path("/dev/null"), show=True)
    out = io.BytesIO()
    console.out = out
    for chunk in chunks:
        console.feed(chunk)
    console.close()
    return out.getvalue(), console


BOOT = [
    b"\x1bc\x1b[?7l\x1b[2J\x1b[0mSeaBIOS (version 1.16.2-debian-1.16.2-1)\r\nBooting from ROM..",
    b"\x1bc\x1b[?7l\x1b[2J\x1b[0m.\rRIG-VM: up: kernel 6.1.0-58-amd64\r\n",
]


@pytest.mark.parametrize("size", [1, 5, 4096])
def test_console_hides_firmware_and_power_off(size: int) -> None:
    raw = b"".join(
        [
            *BOOT,
            b"..F.\r\n1 failed, 3 passed in 2.0s\r\nRIG-VM: command exited with status 1; ",
            b"powering off\r\n[    3.45] sysrq: Power Off\r\n[    3.46] reboot: Power down\r\n",
        ]
    )
    out, console = console_output([raw[i : i + size] for i in range(0, len(raw), size)])
    assert out == b"RIG-VM: up: kernel 6.1.0-58-amd64\n..F.\n1 failed, 3 passed in 2.0s\n"
    assert console.up
    assert console.done
    assert console.fatal is None
    assert console.panic is None


def test_console_shows_partial_lines_and_splits_markers() -> None:
    done = b"RIG-VM: command exited with status 0; powering off\r\n"
    out, _ = console_output([*BOOT, b"dots..", b"..", b"no newline", done])
    assert out.endswith(b"up: kernel 6.1.0-58-amd64\ndots....no newline\n")


def test_console_reports_fatal_and_panic() -> None:
    _, console = console_output([BOOT[0], b"\r\nRIG-VM: FATAL: insmod vcan failed\r\n"])
    assert console.fatal == "insmod vcan failed"
    assert not console.up
    _, console = console_output(
        [b"[ 1.7] Kernel panic - not syncing: VFS: Unable to mount root fs\r\n"]
    )
    assert console.panic == "Kernel panic - not syncing: VFS: Unable to mount root fs"


def test_guest_tmpfs_keeps_the_clone_visible() -> None:
    assert rv.guest_tmpfs([Path("/work/main"), Path("/root")]) == ["/run", "/tmp"]
    assert rv.guest_tmpfs([Path("/tmp/clone"), Path("/root")]) == ["/run"]
    assert rv.guest_tmpfs([Path("/tmpx/clone")]) == ["/run", "/tmp"]


def test_command_line() -> None:
    args = rv.parse_args(["--timeout", "60", "--", "/bin/false", "-x"])
    assert args.command == ["/bin/false", "-x"]
    assert args.timeout == 60.0
    assert rv.parse_args(["sh", "-c", "exit 3"]).command == ["sh", "-c", "exit 3"]
    with pytest.raises(SystemExit):
        rv.parse_args(["--rate-scale", "0", "--", "true"])
