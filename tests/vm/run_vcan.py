"""Run a command inside a small QEMU virtual machine that has SocketCAN and vcan0.

Used through the executable ``tests/vm/run-vcan`` (see docs/vcan.md). The host kernel here
has no CAN; Debian's stock kernel does, as modules. This script:

1. installs qemu-system-x86, busybox-static and cpio with apt-get when they are missing;
2. once per kernel version, fetches Debian's kernel package (the one ``linux-image-amd64``
   depends on) with ``apt-get download``, unpacks it with ``dpkg-deb -x`` and builds a tiny
   busybox initramfs, all under ``<repo>/.cache/vm/<kernel version>/``;
3. boots it under QEMU (TCG) with the host's root shared over 9p; the initramfs mounts it and
   switch_roots into ``tests/vm/guest-init.sh``, which inserts can, can-raw, can-dev and vcan,
   creates vcan0 (MTU 72, so CAN FD works) and runs the command from the repo directory with
   RIG_VCAN_RATE_SCALE set;
4. streams the guest's console to stdout, reads the command's exit status back through the
   shared filesystem and exits with it.

Exit status: the command's own; 124 when the run timed out (QEMU is killed); 125 when the VM
did not come up or could not be prepared (the message says why); 130 on Ctrl-C.

Only the Python standard library is used: this runs with the host's python3 before any venv.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import gzip
import hashlib
import os
import re
import selectors
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
GUEST_INIT = HERE / "guest-init.sh"

EXIT_TIMEOUT = 124
EXIT_VM_FAILED = 125
EXIT_INTERRUPTED = 130

DEFAULT_TIMEOUT_S = 900.0  # the whole CI run must stay under 30 minutes
DEFAULT_BOOT_TIMEOUT_S = 180.0  # boot takes ~10 s under TCG; this is for a slow, loaded host
DEFAULT_RATE_SCALE = 0.15  # Python is ~15x slower in the guest: 1 kHz loop -> 150 Hz

# Debian packages the host needs, and a file each one provides.
HOST_PACKAGES = {
    "qemu-system-x86": "qemu-system-x86_64",
    "busybox-static": "busybox",
    "cpio": "cpio",
}
KERNEL_META_PACKAGE = "linux-image-amd64"

# What the initramfs inserts to reach the host's root over virtio-9p, and what the guest
# inserts afterwards from the unpacked tree. Their dependencies are read from each module's
# .modinfo and inserted first, in order.
BOOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p")
CAN_MODULES = ("can", "can_raw", "can_dev", "vcan")
# Module folders kept when the unpacked tree is pruned (the rest of the 400 MB is dropped).
KEEP_MODULE_DIRS = ("kernel/net/can", "kernel/drivers/net/can")

MARK_UP = "RIG-VM: up"
MARK_FATAL = "RIG-VM: FATAL:"
MARK_DONE = "RIG-VM: command exited with status"
ESC_RE = re.compile(rb"\x1b(?:c|\[[0-9;?]*[A-Za-z])")  # SeaBIOS's resets and clears
HIDDEN_RE = re.compile(
    r"SeaBIOS \(version .*\)$|Booting from ROM\.*$|RIG-VM: command exited with status"
    r"|\[\s*\d+\.\d+\] (sysrq: Power Off|reboot: Power down)$"
)
PANIC_RE = re.compile(r"Kernel panic - not syncing.*")

RUNS_KEPT = 5
MSIZE = 262144


class VmError(Exception):
    """The VM could not be prepared or did not come up; the message says why."""


def log(msg: str) -> None:
    print(f"run-vcan: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- host packages


def _as_root(cmd: list[str]) -> list[str]:
    if os.geteuid() == 0:
        return cmd
    if shutil.which("sudo"):
        return ["sudo", "-n", *cmd]
    raise VmError(f"not root and no sudo: run as root: {shlex.join(cmd)}")


def _run(cmd: Sequence[str], **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), text=True, check=False, **kw)


def _dpkg_installed(pkg: str) -> bool:
    if not shutil.which("dpkg-query"):
        raise VmError("this needs a Debian-like host (dpkg/apt-get not found)")
    res = _run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True)
    return res.returncode == 0 and res.stdout.split()[-1:] == ["installed"]


class Apt:
    """apt-get, with `apt-get update` run at most once per invocation, and only when needed."""

    def __init__(self) -> None:
        self.updated = False
        self.env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}

    def update(self) -> None:
        if self.updated:
            return
        log("apt-get update")
        res = _run(_as_root(["apt-get", "update", "-qq"]), env=self.env)
        if res.returncode != 0:
            raise VmError("apt-get update failed")
        self.updated = True

    def ensure_installed(self, packages: dict[str, str]) -> None:
        missing = [
            p for p, tool in packages.items() if not (_dpkg_installed(p) and shutil.which(tool))
        ]
        if not missing:
            return
        self.update()
        log(f"installing {' '.join(missing)} with apt-get")
        cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing]
        res = _run(_as_root(cmd), env=self.env, stdout=sys.stderr)
        if res.returncode != 0:
            raise VmError(f"apt-get install {' '.join(missing)} failed")

    def kernel_package(self) -> str:
        """The linux-image-X.Y.Z-NN-amd64 package that linux-image-amd64 depends on."""
        for attempt in range(2):
            res = _run(["apt-cache", "depends", KERNEL_META_PACKAGE], capture_output=True)
            found = re.findall(r"Depends:\s*(linux-image-\S+-amd64)\b", res.stdout)
            if res.returncode == 0 and found:
                return str(found[0])
            if attempt == 0:
                self.update()
        raise VmError(f"apt-cache does not know {KERNEL_META_PACKAGE} (after apt-get update)")

    def download(self, pkg: str, dest: Path) -> Path:
        log(f"apt-get download {pkg}")
        res = _run(
            _as_root(["apt-get", "download", "-qq", "-o", "APT::Sandbox::User=root", pkg]),
            cwd=dest,
            env=self.env,
        )
        debs = sorted(dest.glob(f"{pkg}_*.deb"))
        if res.returncode != 0 or not debs:
            self.update()
            res = _run(
                _as_root(["apt-get", "download", "-qq", "-o", "APT::Sandbox::User=root", pkg]),
                cwd=dest,
                env=self.env,
            )
            debs = sorted(dest.glob(f"{pkg}_*.deb"))
        if res.returncode != 0 or not debs:
            raise VmError(f"apt-get download {pkg} failed")
        return debs[-1]


# --------------------------------------------------------------------------- kernel modules


def modinfo(path: Path) -> dict[str, str]:
    """The key=value strings of a kernel module's .modinfo ELF section (name, depends, ...)."""
    try:
        return _modinfo(path.read_bytes(), path)
    except (struct.error, ValueError, IndexError) as exc:
        raise VmError(
            f"{path}: cannot read its .modinfo ({exc}); remove the cache folder to rebuild it"
        ) from exc


def _modinfo(data: bytes, path: Path) -> dict[str, str]:
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise VmError(f"{path}: not a 64-bit little-endian ELF module")
    (shoff,) = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        name, _type, _flags, _addr, offset, size = struct.unpack_from(
            "<IIQQQQ", data, shoff + i * shentsize
        )
        return name, offset, size

    _, str_off, _ = section(shstrndx)
    for i in range(shnum):
        name_off, offset, size = section(i)
        end = data.index(b"\0", str_off + name_off)
        if data[str_off + name_off : end] == b".modinfo":
            info: dict[str, str] = {}
            for entry in data[offset : offset + size].split(b"\0"):
                key, sep, value = entry.decode("utf-8", "replace").partition("=")
                if sep and key not in info:
                    info[key] = value
            return info
    return {}


def module_name(path: Path | str) -> str:
    base = Path(path).name
    for suffix in (".ko", ".ko.xz", ".ko.zst", ".ko.gz"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
    return base.replace("-", "_")


class ModuleTree:
    """The modules of an unpacked kernel: find them by name, order them by dependency."""

    def __init__(self, moddir: Path) -> None:
        self.moddir = moddir
        self.paths: dict[str, Path] = {}
        for p in sorted(moddir.rglob("*.ko*")):
            self.paths.setdefault(module_name(p), p)
        builtin = moddir / "modules.builtin"
        lines = builtin.read_text().split() if builtin.exists() else []
        self.builtin = {module_name(line) for line in lines}
        self._deps: dict[str, list[str]] = {}

    def deps(self, name: str) -> list[str]:
        if name not in self._deps:
            path = self.paths[name]
            if path.suffix != ".ko":
                raise VmError(f"{path}: compressed modules are not supported yet")
            raw = modinfo(path).get("depends", "")
            self._deps[name] = [d.replace("-", "_") for d in raw.split(",") if d]
        return self._deps[name]

    def load_order(self, targets: Iterable[str]) -> list[str]:
        """Modules to insert, dependencies first; built-in modules are left out."""
        order: list[str] = []
        visiting: set[str] = set()

        def visit(name: str, wanted_by: str) -> None:
            if name in order or name in self.builtin:
                return
            if name not in self.paths:
                raise VmError(
                    f"kernel module {name} (wanted by {wanted_by}) is not in {self.moddir}"
                )
            if name in visiting:
                raise VmError(f"kernel module dependency cycle at {name}")
            visiting.add(name)
            for dep in self.deps(name):
                visit(dep, name)
            visiting.discard(name)
            order.append(name)

        for target in targets:
            visit(target, "run-vcan")
        return order


# --------------------------------------------------------------------------- the cache


def stage1_init(boot_modules: Sequence[str]) -> str:
    """The initramfs's /init: reach the host's root over 9p and switch_root into stage 2."""
    mods = " ".join(boot_modules)
    return f"""#!/bin/busybox sh
# rig vcan VM, stage 1 (initramfs /init, generated by tests/vm/run_vcan.py).
/bin/busybox mkdir -p /dev /proc /sys /mnt
/bin/busybox mount -t devtmpfs devtmpfs /dev
exec </dev/console >/dev/console 2>&1
/bin/busybox --install -s /bin
export PATH=/bin
fatal() {{
  echo "{MARK_FATAL} $*"
  echo o > /proc/sysrq-trigger
  sleep 10
  poweroff -f
}}
mount -t proc proc /proc
mount -t sysfs sysfs /sys
for m in {mods}; do
  insmod /lib/modules/$m.ko || fatal "initramfs: insmod $m failed"
done
mount -t 9p -o trans=virtio,version=9p2000.L,msize={MSIZE} hostroot /mnt \\
  || fatal "initramfs: cannot mount the host's root over 9p (mount_tag hostroot)"
[ -n "${{rigrun:-}}" ] || fatal "initramfs: no rigrun= on the kernel command line"
[ -r "/mnt$rigrun/env.sh" ] || fatal "initramfs: $rigrun/env.sh not found on the host root"
. "/mnt$rigrun/env.sh"
[ -x "/mnt$RIG_VM_BUSYBOX" ] || fatal "initramfs: $RIG_VM_BUSYBOX not found on the host root"
[ -r "/mnt$RIG_VM_STAGE2" ] || fatal "initramfs: $RIG_VM_STAGE2 not found on the host root"
mount --move /dev /mnt/dev
mount --move /proc /mnt/proc
mount --move /sys /mnt/sys
exec switch_root /mnt "$RIG_VM_BUSYBOX" sh "$RIG_VM_STAGE2"
"""


class Cache:
    """<cache>/<kver>/{tree/, initramfs.cpio.gz, ...}; <cache>/current names the kernel in use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.runs = root / "runs"

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / "lock", "w") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def kdir(self, kver: str) -> Path:
        return self.root / kver

    def current(self) -> str | None:
        f = self.root / "current"
        if not f.exists():
            return None
        kver = f.read_text().strip()
        return kver if (self.kdir(kver) / "tree.complete").exists() else None

    def prepare(self, apt: Apt, busybox: Path, refresh: bool) -> Kernel:
        with self.locked():
            kver = None if refresh else self.current()
            if kver is None:
                pkg = apt.kernel_package()
                kver = pkg.removeprefix("linux-image-")
                if not (self.kdir(kver) / "tree.complete").exists():
                    t0 = time.monotonic()
                    self._fetch_kernel(apt, pkg, kver)
                    log(f"kernel {kver} cached in {time.monotonic() - t0:.1f} s")
                (self.root / "current").write_text(kver + "\n")
            kernel = Kernel(self.kdir(kver), kver)
            kernel.ensure_initramfs(busybox)
            return kernel

    def _fetch_kernel(self, apt: Apt, pkg: str, kver: str) -> None:
        kdir = self.kdir(kver)
        if kdir.exists():
            shutil.rmtree(kdir)
        tmp = Path(tempfile.mkdtemp(prefix=f"{kver}.", suffix=".tmp", dir=self.root))
        try:
            os.chmod(tmp, 0o755)  # apt-get download's sandbox user must see the folder
            deb = apt.download(pkg, tmp)
            log(f"dpkg-deb -x {deb.name}")
            tree = tmp / "tree"
            res = _run(["dpkg-deb", "-x", str(deb), str(tree)])
            if res.returncode != 0:
                raise VmError(f"dpkg-deb -x {deb} failed")
            (tmp / "package").write_text(deb.name + "\n")
            deb.unlink()
            moddir = _find_moddir(tree, kver)
            if not (tree / "boot" / f"vmlinuz-{kver}").exists():
                raise VmError(f"{deb.name} has no boot/vmlinuz-{kver}")
            mods = ModuleTree(moddir)
            needed = set(mods.load_order(BOOT_MODULES)) | set(mods.load_order(CAN_MODULES))
            _prune(tree, moddir, {mods.paths[n] for n in needed})
            os.rename(tmp, kdir)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        (kdir / "tree.complete").write_text(pkg + "\n")


def _find_moddir(tree: Path, kver: str) -> Path:
    for cand in (tree / "lib" / "modules" / kver, tree / "usr" / "lib" / "modules" / kver):
        if cand.is_dir():
            return cand
    raise VmError(f"no lib/modules/{kver} in the unpacked kernel package")


def _prune(tree: Path, moddir: Path, needed: set[Path]) -> None:
    """Keep vmlinuz, config, the modules.* lists, the needed modules and all CAN drivers."""
    keep_dirs = [moddir / d for d in KEEP_MODULE_DIRS]
    for p in sorted(tree.rglob("*"), reverse=True):
        if p.is_dir():
            with contextlib.suppress(OSError):
                p.rmdir()  # only empty ones
            continue
        if p.parent == tree / "boot" and p.name.startswith(("vmlinuz-", "config-")):
            continue
        if p.parent == moddir and p.name.startswith("modules."):
            continue
        if p in needed or any(d in p.parents for d in keep_dirs):
            continue
        p.unlink()


class Kernel:
    def __init__(self, kdir: Path, kver: str) -> None:
        self.kdir = kdir
        self.kver = kver
        self.tree = kdir / "tree"
        self.moddir = _find_moddir(self.tree, kver)
        self.vmlinuz = self.tree / "boot" / f"vmlinuz-{kver}"
        self.initramfs = kdir / "initramfs.cpio.gz"
        self.modules = ModuleTree(self.moddir)
        self.boot_order = self.modules.load_order(BOOT_MODULES)
        self.can_order = self.modules.load_order(CAN_MODULES)

    def ensure_initramfs(self, busybox: Path) -> None:
        init = stage1_init(self.boot_order)
        key = hashlib.sha256()
        key.update(init.encode())
        key.update(busybox.read_bytes())
        for name in self.boot_order:
            key.update(self.modules.paths[name].read_bytes())
        keyfile = self.kdir / "initramfs.key"
        if self.initramfs.exists() and keyfile.exists() and keyfile.read_text() == key.hexdigest():
            return
        log(f"building the initramfs for {self.kver}")
        with tempfile.TemporaryDirectory(dir=self.kdir) as tmpname:
            stage = Path(tmpname) / "root"
            for d in ("bin", "dev", "proc", "sys", "mnt", "lib/modules"):
                (stage / d).mkdir(parents=True)
            shutil.copy2(busybox, stage / "bin" / "busybox")
            for name in self.boot_order:
                shutil.copy2(self.modules.paths[name], stage / "lib" / "modules" / f"{name}.ko")
            (stage / "init").write_text(init)
            (stage / "init").chmod(0o755)
            with contextlib.suppress(PermissionError):  # stage 1 copes without it
                os.mknod(stage / "dev" / "console", 0o600 | 0o020000, os.makedev(5, 1))
            files = sorted(str(p.relative_to(stage)) for p in stage.rglob("*"))
            res = subprocess.run(
                ["cpio", "--quiet", "-o", "-H", "newc", "-R", "0:0"],
                input=("\n".join(files) + "\n").encode(),
                cwd=stage,
                capture_output=True,
                check=False,
            )
            if res.returncode != 0:
                raise VmError(f"cpio failed: {res.stderr.decode(errors='replace').strip()}")
            tmp_out = self.initramfs.with_suffix(".tmp")
            tmp_out.write_bytes(gzip.compress(res.stdout, compresslevel=6))
            os.replace(tmp_out, self.initramfs)
        keyfile.write_text(key.hexdigest())


# --------------------------------------------------------------------------- one run


class Console:
    """Copies QEMU's output to stdout and a log file, and watches for the guest's markers.

    On stdout, \r\n becomes \n, and the firmware's banner and terminal resets, the guest's own
    power-off lines and the kernel's power-off messages are left out (they stay in the log), so
    that the command's output (the pytest summary) is the last thing shown. Partial lines (the
    progress dots of pytest -q) are shown as they come.
    """

    def __init__(self, logpath: Path, show: bool) -> None:
        self.log = open(logpath, "wb")  # noqa: SIM115 - closed in close()
        self.show = show
        self.out = sys.stdout.buffer
        self.pending_cr = False
        self.cur = b""  # the line being received
        self.cur_shown = 0  # how much of it is already on stdout
        self.up = False
        self.t_up: float | None = None
        self.done = False
        self.fatal: str | None = None
        self.panic: str | None = None
        self.tail: list[str] = []

    def feed(self, chunk: bytes) -> None:
        self.log.write(chunk)
        self.log.flush()
        if self.pending_cr:
            chunk = b"\r" + chunk
            self.pending_cr = False
        if chunk.endswith(b"\r"):
            chunk = chunk[:-1]
            self.pending_cr = True
        self.cur += chunk.replace(b"\r\n", b"\n")
        while b"\n" in self.cur:
            line, self.cur = self.cur.split(b"\n", 1)
            self._line(line)
        if not self.show or (self.cur_shown == 0 and self._may_hide(self.cur)):
            return  # hold it until the line is complete
        end = self._showable(self.cur_shown)
        if end > self.cur_shown:
            self._write(self.cur[self.cur_shown : end])
            self.cur_shown = end

    def _showable(self, start: int) -> int:
        """How much of the partial line can be shown: not a marker that may follow."""
        mark = b"RIG-VM:"
        i = self.cur.find(mark, start)
        if i >= 0:
            return i
        for k in range(min(len(mark), len(self.cur) - start), 0, -1):
            if mark.startswith(self.cur[-k:]):
                return len(self.cur) - k
        return len(self.cur)

    def _line(self, raw: bytes) -> None:
        # A marker can follow other output on the same line: the firmware's last line is at
        # times cut short by the kernel's start, and a command's output may lack a final \n.
        idx = raw.find(b"RIG-VM: ")
        if idx > 0 and idx >= self.cur_shown:
            head = raw[:idx]
            if ESC_RE.sub(b"", head).strip() or self.cur_shown:
                self._line(head)
            self.cur_shown = 0
            raw = raw[idx:]
        text = ESC_RE.sub(b"", raw).decode("utf-8", "replace").strip("\r")
        shown, self.cur_shown = self.cur_shown, 0
        booting = not self.up
        self._check(text)
        if not self.show:
            return
        if shown:
            self._write(raw[shown:] + b"\n")
        elif not HIDDEN_RE.match(text):
            self._write((text.encode() if booting else raw) + b"\n")

    def _may_hide(self, partial: bytes) -> bool:
        if not self.up or self.done:
            return True
        head = ESC_RE.sub(b"", partial)[:7]
        return head.startswith(b"[") or b"RIG-VM:".startswith(head) or head.startswith(b"RIG-VM:")

    def _write(self, data: bytes) -> None:
        self.out.write(data)
        self.out.flush()

    def _check(self, line: str) -> None:
        self.tail = [*self.tail[-29:], line]
        if line.startswith(MARK_UP):
            self.up = True
            self.t_up = time.monotonic()
        elif line.startswith(MARK_DONE):
            self.done = True
        elif MARK_FATAL in line:
            self.fatal = line.split(MARK_FATAL, 1)[1].strip()
        elif (m := PANIC_RE.search(line)) and self.panic is None:
            self.panic = m.group(0).strip()

    def close(self) -> None:
        if self.cur:
            self._line(self.cur)
            self.cur = b""
        self.out.flush()
        self.log.close()


def _env_sh(values: dict[str, str]) -> str:
    lines = ["# written by tests/vm/run_vcan.py for one run; sourced by the guest"]
    lines += [f"{k}={shlex.quote(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def guest_tmpfs(needed: Iterable[Path]) -> list[str]:
    """Host folders the guest may hide under a tmpfs of its own: /run and /tmp, unless a path
    the run needs (the repo, the cache, HOME, ...) is under one; a clone in /tmp must stay seen.
    """
    real = [Path(os.path.realpath(p)) for p in needed]
    return [d for d in ("/run", "/tmp") if not any(Path(d) in (p, *p.parents) for p in real)]


def _guest_env(args: argparse.Namespace, tmpfs: Sequence[str]) -> list[str]:
    """NAME=VALUE pairs the guest command runs with (a clean environment, like cron's)."""
    tty = sys.stdout.isatty()
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "TERM": os.environ.get("TERM", "dumb") if tty else "dumb",
        "COLUMNS": str(shutil.get_terminal_size((100, 24)).columns),
        "RIG_VM": "1",
        "RIG_VCAN_RATE_SCALE": repr(args.rate_scale),
    }
    if not tty:
        env["PY_COLORS"] = "0"
    if "/tmp" not in tmpfs and "/run" in tmpfs:
        env["TMPDIR"] = "/run/tmp"  # the guest's own tmpfs (unix sockets do not work on 9p)
    for name in ("CI", "PYTHONHASHSEED", "HYPOTHESIS_PROFILE"):
        if name in os.environ:
            env[name] = os.environ[name]
    for item in args.env:
        name, sep, value = item.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise VmError(f"--env wants NAME=VALUE, got {item!r}")
        env[name] = value
    return [f"{k}={v}" for k, v in env.items()]


def _prune_runs(runs: Path, keep: int) -> None:
    old = sorted((p for p in runs.iterdir() if p.is_dir()), key=lambda p: p.name)[:-keep]
    for p in old:
        shutil.rmtree(p, ignore_errors=True)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        proc.wait()


def run_vm(args: argparse.Namespace, kernel: Kernel, cache: Cache, busybox: Path) -> int:
    cache.runs.mkdir(parents=True, exist_ok=True)
    run = Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=cache.runs))
    run = run.resolve()
    if re.search(r"[\s\"']", str(run)) or not str(run).isascii():
        raise VmError(f"the run folder {run} must be a plain path (no spaces or quotes)")
    (run / "cmd").write_text("exec " + shlex.join(args.command) + "\n")
    home = os.environ.get("HOME", "/root")
    tmpfs = guest_tmpfs([REPO, cache.root, run, Path(home), busybox, kernel.kdir])
    (run / "env.sh").write_text(
        _env_sh(
            {
                "RIG_REPO": str(REPO),
                "RIG_VM_RUN": str(run),
                "RIG_VM_BUSYBOX": str(busybox),
                "RIG_VM_STAGE2": str(GUEST_INIT),
                "RIG_VM_MODDIR": str(kernel.moddir),
                "RIG_VM_CAN_MODULES": " ".join(kernel.can_order),
                "RIG_VM_CAN_PATHS": " ".join(
                    str(kernel.modules.paths[m]) for m in kernel.can_order
                ),
                "RIG_VCAN_RATE_SCALE": repr(args.rate_scale),
                "RIG_VM_TMPFS": " ".join(tmpfs),
                "RIG_VM_GUEST_ENV": shlex.join(_guest_env(args, tmpfs)),
            }
        )
    )
    loglevel = "loglevel=7" if args.kernel_log else "quiet loglevel=3"
    cmdline = f"console=ttyS0 panic=-1 {loglevel} rigrun={run}"
    # fmt: off
    qemu = [
        "qemu-system-x86_64",
        "-accel", "tcg,thread=multi",  # KVM guests hang at boot on this kind of host
        "-cpu", "max",  # numpy's wheels use instructions the default CPU model lacks
        "-smp", str(args.smp),
        "-m", str(args.mem),
        "-nographic", "-no-reboot", "-nic", "none",
        "-kernel", str(kernel.vmlinuz),
        "-initrd", str(kernel.initramfs),
        "-append", cmdline,
        "-virtfs",
        "local,path=/,mount_tag=hostroot,security_model=passthrough,id=h0,multidevs=remap",
    ]
    # fmt: on
    (run / "qemu.cmd").write_text(shlex.join(qemu) + "\n")
    log(
        f"booting kernel {kernel.kver} under QEMU (TCG, {args.smp} CPUs, {args.mem} MiB); "
        f"rate scale {args.rate_scale}; timeout {args.timeout:.0f} s; console log {run}/console.log"
    )
    log(f"guest command: {shlex.join(args.command)}")

    console = Console(run / "console.log", show=True)
    t0 = time.monotonic()
    timed_out: str | None = None
    proc = subprocess.Popen(
        qemu,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    assert proc.stdout is not None
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        fd = proc.stdout.fileno()
        while sel.get_map():  # until QEMU closes its output, i.e. exits
            for _ in sel.select(timeout=0.5):
                chunk = os.read(fd, 65536)
                if chunk:
                    console.feed(chunk)
                else:
                    sel.unregister(proc.stdout)
            now = time.monotonic() - t0
            if (console.panic or console.fatal) and proc.poll() is None:
                # The guest powers itself off (panic=-1 and -no-reboot for a panic); if it has
                # not within 15 s, it is killed below.
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    break
            if not console.up and now > args.boot_timeout:
                timed_out = (
                    f"the VM did not come up within {args.boot_timeout:.0f} s (--boot-timeout)"
                )
                break
            if now > args.timeout:
                timed_out = f"the run did not finish within {args.timeout:.0f} s (--timeout)"
                break
    except KeyboardInterrupt:
        _kill(proc)
        console.close()
        log("interrupted; QEMU killed")
        return EXIT_INTERRUPTED
    finally:
        _kill(proc)
    console.close()
    elapsed = time.monotonic() - t0
    _prune_runs(cache.runs, RUNS_KEPT)

    def explain(what: str, code: int) -> int:
        log(f"ERROR: {what}")
        if console.tail:
            log("last console lines:\n    " + "\n    ".join(console.tail[-15:]))
        log(f"full console log: {run / 'console.log'}")
        return code

    if timed_out:
        return explain(f"{timed_out}; QEMU was killed", EXIT_TIMEOUT)
    status_file = run / "status"
    if status_file.exists():
        text = status_file.read_text().strip()
        rc = int(text) if text.isdigit() else EXIT_VM_FAILED
        boot = f"up after {console.t_up - t0:.1f} s, " if console.t_up is not None else ""
        log(f"guest command exited with status {rc} ({boot}{elapsed:.1f} s in all)")
        return rc
    if console.fatal:
        return explain(f"the VM did not come up: {console.fatal}", EXIT_VM_FAILED)
    if console.panic:
        return explain(f"the VM did not come up: {console.panic}", EXIT_VM_FAILED)
    if console.up:
        return explain(
            f"the guest stopped without a result (QEMU exited with {proc.returncode})",
            EXIT_VM_FAILED,
        )
    return explain(
        f"the VM did not come up (QEMU exited with {proc.returncode} after {elapsed:.1f} s)",
        EXIT_VM_FAILED,
    )


# --------------------------------------------------------------------------- main


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    default_cmd = [
        str(REPO / ".venv" / "bin" / "python"),
        "-m",
        "pytest",
        "-m",
        "vcan",
        "-q",
        str(REPO / "tests"),
    ]
    p = argparse.ArgumentParser(
        prog="tests/vm/run-vcan",
        description="Run a command (default: the vcan test suite) in a QEMU VM with vcan0.",
        epilog=f"default command: {shlex.join(default_cmd)}. Exit status: the command's own; "
        f"{EXIT_TIMEOUT} on timeout; {EXIT_VM_FAILED} when the VM did not come up.",
    )
    p.add_argument(
        "--timeout",
        type=_positive,
        default=_positive(os.environ.get("RIG_VM_TIMEOUT", str(DEFAULT_TIMEOUT_S))),
        help="seconds for the whole run, boot included; QEMU is killed after it "
        "(default: $RIG_VM_TIMEOUT or %(default)s)",
    )
    p.add_argument(
        "--boot-timeout",
        type=_positive,
        default=DEFAULT_BOOT_TIMEOUT_S,
        help="seconds until the guest has vcan0 up (default %(default)s)",
    )
    p.add_argument(
        "--rate-scale",
        type=_positive,
        default=_positive(os.environ.get("RIG_VM_RATE_SCALE", str(DEFAULT_RATE_SCALE))),
        help="RIG_VCAN_RATE_SCALE in the guest (default: $RIG_VM_RATE_SCALE or %(default)s)",
    )
    p.add_argument("--smp", type=int, default=2, help="guest CPUs (default %(default)s)")
    p.add_argument("--mem", type=int, default=2048, help="guest MiB (default %(default)s)")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="extra environment variable for the guest command (repeatable)",
    )
    p.add_argument("--kernel-log", action="store_true", help="show the kernel's boot messages")
    p.add_argument(
        "--update-kernel",
        action="store_true",
        help="look up linux-image-amd64 again and use (and cache) its current kernel",
    )
    p.add_argument(
        "--prepare-only",
        action="store_true",
        help="install packages and build the cache, do not boot",
    )
    p.add_argument(
        "command",
        nargs=argparse.REMAINDER,
        help="command to run in the guest, from the repo folder (after --)",
    )
    args = p.parse_args(argv)
    if args.command and args.command[0] == "--":
        args.command = args.command[1:]
    if not args.command:
        args.command = default_cmd
        if not Path(default_cmd[0]).exists():
            p.error(f"{default_cmd[0]} does not exist: run `make setup` first")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    cache = Cache(Path(os.environ.get("RIG_VM_CACHE") or REPO / ".cache" / "vm").resolve())
    try:
        apt = Apt()
        apt.ensure_installed(HOST_PACKAGES)
        busybox_s = shutil.which("busybox") or "/bin/busybox"
        busybox = Path(busybox_s).resolve()
        if not GUEST_INIT.exists():
            raise VmError(f"{GUEST_INIT} is missing")
        kernel = cache.prepare(apt, busybox, refresh=args.update_kernel)
        if args.prepare_only:
            log(f"cache ready: {kernel.kdir}")
            return 0
        return run_vm(args, kernel, cache, busybox)
    except VmError as exc:
        log(f"ERROR: {exc}")
        return EXIT_VM_FAILED
    except KeyboardInterrupt:
        log("interrupted")
        return EXIT_INTERRUPTED


def _on_sigterm(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt  # same clean-up as Ctrl-C: QEMU is killed


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _on_sigterm)
    sys.exit(main())
