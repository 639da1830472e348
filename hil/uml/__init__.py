"""Run a command with a working SocketCAN ``vcan0``, in a User-mode Linux guest if need be.

The kernel of this project's build machine has no CAN at all, so ``hil vcan-run -- CMD``
(hil/commands/vcan_run.py)
first tries the running kernel (vcan0 already up, or ``ip link add dev vcan0 type vcan``
works) and otherwise boots Debian's ``linux.uml`` (kernel 6.1 with CAN modules) with the
host's root as a read-only hostfs root, loads can/can-raw/vcan, raises vcan0 and runs CMD
chrooted in an overlay of the host root. CMD sees the same files, the same Python and the
same environment; its stdout/stderr are streamed back and its exit status is propagated.
See docs/vcan.md.
"""
from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import BinaryIO, Iterable, Mapping, Sequence

from host.errors import UserError

UML_BINARY = Path("/usr/bin/linux.uml")
UML_MODULE_ROOT = Path("/usr/lib/uml/modules")
BUSYBOX_CANDIDATES = (Path("/bin/busybox"), Path("/usr/bin/busybox"))
IP_CANDIDATES = (Path("/usr/sbin/ip"), Path("/sbin/ip"), Path("/usr/bin/ip"), Path("/bin/ip"))
# Host folder shared writable with every guest; per-run folders live below it.
SHARED_DIR = Path(os.environ.get("UPRISE_VCAN_SHARED", "/tmp/uprise-vcan"))
# Modules to load in the guest (dependencies are added from modules.dep).
GUEST_MODULES = ("overlay", "can-raw", "can-bcm", "vcan", "vxcan")
RMEM_BYTES = 8 * 1024 * 1024
DEFAULT_MEM = "2G"
HERE = Path(__file__).resolve().parent   # init.sh, ptrace_shim.c
# Environment variables that describe the calling shell, not the command.
_ENV_SKIP = {"PWD", "OLDPWD", "SHLVL", "_"}
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class VcanError(UserError):
    """vcan0 could not be provided (missing tool, guest failure): one line."""


@dataclasses.dataclass
class RunResult:
    returncode: int
    mode: str                    # "native" or "uml"
    boot_s: float | None = None  # UML only: launch -> guest ready to run CMD
    total_s: float = 0.0
    run_dir: Path | None = None  # UML only, kept when keep=True or on failure


# --------------------------------------------------------------------------- native path

def _iface_up(iface: str) -> bool | None:
    """True/False for an existing interface's IFF_UP, None when it does not exist."""
    flags = Path("/sys/class/net", iface, "flags")
    try:
        return bool(int(flags.read_text().strip(), 16) & 0x1)
    except (OSError, ValueError):
        return None


def _quiet(cmd: Sequence[str]) -> bool:
    try:
        return subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def native_vcan(iface: str = "vcan0", create: bool = True) -> bool:
    """Is ``iface`` usable by the running kernel (raising or creating it when allowed)?"""
    state = _iface_up(iface)
    if state:
        return True
    if not create:
        return False
    ip = _first(IP_CANDIDATES) or shutil.which("ip")
    if ip is None:
        return False
    if state is None:
        if shutil.which("modprobe"):
            _quiet(["modprobe", "vcan"])
        if not _quiet([str(ip), "link", "add", "dev", iface, "type", "vcan"]):
            return False
    return _quiet([str(ip), "link", "set", "up", iface]) and bool(_iface_up(iface))


# --------------------------------------------------------------------------- UML pieces

def _first(paths: Iterable[Path]) -> Path | None:
    return next((p for p in paths if p.exists()), None)


def _apt_install(package: str) -> None:
    """Install a Debian package when we are root and apt-get exists; silent no-op otherwise."""
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        return
    print(f"vcan-run: installing {package} with apt-get", file=sys.stderr)
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", package],
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)


def _require(found, package: str, what: str, install: bool):
    path = found()
    if path is None and install:
        _apt_install(package)
        path = found()
    if path is None:
        raise VcanError(f"{what} not found: install the Debian package {package} "
                        f"(apt-get install {package})")
    return path


@dataclasses.dataclass(frozen=True)
class UmlKit:
    linux: Path
    module_dir: Path   # /usr/lib/uml/modules/<version>
    busybox: Path
    ip: Path
    shim: Path


def _module_dir(linux: Path) -> Path | None:
    """The module tree matching the UML kernel (several versions may be unpacked)."""
    if not UML_MODULE_ROOT.is_dir():
        return None
    try:
        version = subprocess.run([str(linux), "--version"], capture_output=True, text=True,
                                 timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        version = ""
    if version and (UML_MODULE_ROOT / version / "modules.dep").is_file():
        return UML_MODULE_ROOT / version
    dirs = sorted(d for d in UML_MODULE_ROOT.iterdir() if (d / "modules.dep").is_file())
    return dirs[-1] if dirs else None


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "uprise" / "uml"


def build_shim(source: Path = HERE / "ptrace_shim.c", out_dir: Path | None = None) -> Path:
    """Compile the ptrace XSAVE shim once per source version into the cache folder."""
    src = source.read_bytes()
    out_dir = out_dir or cache_dir()
    target = out_dir / f"ptrace_shim-{hashlib.sha256(src).hexdigest()[:12]}.so"
    if target.exists():
        return target
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        raise VcanError("no C compiler for the UML ptrace shim: install the Debian package gcc")
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    proc = subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-o", tmp, str(source), "-ldl"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        first = (proc.stderr.strip().splitlines() or ["?"])[0]
        raise VcanError(f"building {source.name} failed: {first}")
    os.replace(tmp, target)  # atomic: concurrent first runs do not see half a file
    return target


def uml_kit(install: bool = True) -> UmlKit:
    """Locate (and, as root, install) everything the guest needs; VcanError if impossible."""
    linux = _require(lambda: UML_BINARY if UML_BINARY.exists() else None,
                     "user-mode-linux", str(UML_BINARY), install)
    module_dir = _require(lambda: _module_dir(linux), "user-mode-linux",
                          f"UML kernel modules under {UML_MODULE_ROOT}", install)
    busybox = _require(lambda: _first(BUSYBOX_CANDIDATES), "busybox-static", "busybox", install)
    ip = _require(lambda: _first(IP_CANDIDATES), "iproute2", "ip (iproute2)", install)
    return UmlKit(linux, module_dir, busybox, ip, build_shim())


def uml_unavailable_reason() -> str | None:
    """Why a UML guest cannot run here (None when it can); installs nothing."""
    try:
        uml_kit(install=False)
    except VcanError as exc:
        return str(exc)
    return None


def resolve_modules(module_dir: Path, names: Iterable[str]) -> list[Path]:
    """Module files for ``names`` and their dependencies, dependencies first (modules.dep)."""
    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in (module_dir / "modules.dep").read_text().splitlines():
        if ":" not in line:
            continue
        mod, rest = line.split(":", 1)
        mod = mod.strip()
        deps[mod] = rest.split()
        base = os.path.basename(mod).split(".ko")[0]
        by_name[base] = by_name[base.replace("_", "-")] = mod
    order: list[str] = []

    def visit(mod: str) -> None:
        if mod in order:
            return
        # modules.dep lists the full closure, deepest last: load in reverse order.
        for dep in reversed(deps.get(mod, [])):
            visit(dep)
        order.append(mod)

    for name in names:
        mod = by_name.get(name) or by_name.get(name.replace("-", "_"))
        if mod is None:
            raise VcanError(f"UML module {name} not found in {module_dir}/modules.dep")
        visit(mod)
    return [module_dir / m for m in order]


def _guests_per_cpu() -> dict[int, int]:
    """How many running linux.uml guests are pinned to each CPU (helpers not counted)."""
    procs: dict[int, tuple[int, str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if (d / "comm").read_text().strip() != "linux.uml":
                continue
            status = (d / "status").read_text()
        except OSError:
            continue
        ppid = int(re.search(r"^PPid:\s*(\d+)", status, re.M).group(1))
        cpus = re.search(r"^Cpus_allowed_list:\s*(\S+)", status, re.M).group(1)
        procs[int(d.name)] = (ppid, cpus)
    count: dict[int, int] = {}
    for ppid, cpus in procs.values():
        if ppid not in procs and cpus.isdigit():
            count[int(cpus)] = count.get(int(cpus), 0) + 1
    return count


def pick_cpu(sample_s: float = 0.03) -> int:
    """The allowed CPU with the fewest pinned guests, then the idlest over a short sample."""
    allowed = sorted(os.sched_getaffinity(0))

    def idle() -> dict[int, int]:
        out = {}
        for line in Path("/proc/stat").read_text().splitlines():
            m = re.match(r"cpu(\d+)\s+(.*)", line)
            if m:
                f = [int(x) for x in m.group(2).split()]
                out[int(m.group(1))] = f[3] + (f[4] if len(f) > 4 else 0)
        return out

    try:
        guests = _guests_per_cpu()
        a = idle()
        time.sleep(sample_s)
        b = idle()
        return min(allowed, key=lambda c: (guests.get(c, 0), -(b.get(c, 0) - a.get(c, 0)), -c))
    except (OSError, AttributeError):
        return allowed[-1]


def _prune_old_runs(max_age_s: float = 2 * 86400) -> None:
    """Drop per-run folders left by failed guests two days ago or more."""
    now = time.time()
    for d in SHARED_DIR.glob("run-*"):
        try:
            if now - d.stat().st_mtime > max_age_s:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass


def guest_python_dir() -> str:
    """Folder of the running Python, put first on the guest PATH (no pyenv shim there).

    In a virtualenv the venv's bin folder is kept (its python is a symlink; resolving it
    would lose the venv); otherwise the real path of the interpreter is used.
    """
    if sys.prefix != sys.base_prefix:
        return os.path.dirname(os.path.abspath(sys.executable))
    return os.path.dirname(os.path.realpath(sys.executable))


def guest_env(env: Mapping[str, str], cwd: str) -> dict[str, str]:
    out = {k: v for k, v in env.items() if k not in _ENV_SKIP and _ENV_NAME.match(k)}
    pydir = guest_python_dir()
    path = [p for p in out.get("PATH", os.defpath).split(os.pathsep) if p and p != pydir]
    out["PATH"] = os.pathsep.join([pydir] + path)
    out["PWD"] = cwd
    out["UPRISE_VCAN_GUEST"] = "uml"
    out["UPRISE_VCAN_SHARED"] = str(SHARED_DIR)
    return out


def command_script(cmd: Sequence[str], cwd: str, env: Mapping[str, str], run_dir: Path) -> str:
    """The /bin/sh script the guest runs: redirect, cd, set the environment, exec CMD."""
    q = shlex.quote
    lines = [
        "# generated by hil/uml/__init__.py",
        f"exec >{q(str(run_dir / 'stdout'))} 2>{q(str(run_dir / 'stderr'))} </dev/null",
        f"cd -- {q(cwd)} || exit 126",
    ]
    lines += [f"export {k}={q(v)}" for k, v in sorted(env.items())]
    lines.append("exec " + " ".join(q(a) for a in cmd))
    return "\n".join(lines) + "\n"


def writable_dirs(cwd: str, extra: Iterable[str] = ()) -> list[str]:
    """Host folders mounted writable in the guest: the shared folder, cwd's repo, extras.

    Nested entries are dropped (the parent's hostfs mount already covers them); "/" is
    never mounted writable.
    """
    wanted = [str(SHARED_DIR), _repo_root(cwd)] + [os.path.realpath(e) for e in extra]
    dirs = sorted({d for d in wanted if d != "/"})
    return [d for d in dirs if not any(d != p and d.startswith(p.rstrip("/") + "/") for p in dirs)]


def _repo_root(cwd: str) -> str:
    p = Path(cwd)
    for d in (p, *p.parents):
        if (d / ".git").exists():
            return str(d)
    return str(p)


class _Tail:
    """Forward bytes appended to a file (written by the guest through hostfs) to a sink."""

    def __init__(self, path: Path, sink: BinaryIO | None):
        self.path, self.sink, self.pos = path, sink, 0

    def pump(self) -> None:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.pos)
                data = f.read()
        except FileNotFoundError:
            return
        if data:
            self.pos += len(data)
            if self.sink is not None:
                self.sink.write(data)
                self.sink.flush()


def _raise_terminated(signum, frame):
    raise SystemExit(128 + signum)


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # our own session: linux.uml and its helpers
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


def run_uml(cmd: Sequence[str], cwd: str, env: Mapping[str, str], *,
            rw_dirs: Iterable[str] = (), mem: str = DEFAULT_MEM,
            stdout: BinaryIO | None = None, stderr: BinaryIO | None = None,
            timeout: float | None = None, cpu: int | None = None, keep: bool = False,
            install: bool = True) -> RunResult:
    """Boot a UML guest with vcan0 and run ``cmd`` in it; output goes to the sinks."""
    t0 = time.monotonic()  # boot time includes finding the kit and building the shim
    allowed = sorted(os.sched_getaffinity(0))
    if cpu is not None and cpu != -1 and cpu not in allowed:
        raise VcanError(f"--cpu {cpu}: not one of the CPUs this process may use {allowed} (or -1)")
    if not re.fullmatch(r"[1-9][0-9]*[KMG]?", mem):
        raise VcanError(f"--mem {mem!r}: expected a size like 2G or 1536M")
    if timeout is not None and timeout <= 0:
        raise VcanError(f"--timeout {timeout:g}: must be positive")
    kit = uml_kit(install=install)
    SHARED_DIR.mkdir(parents=True, exist_ok=True)
    try:
        SHARED_DIR.chmod(0o1777)
    except PermissionError:
        pass  # someone else's; usable if it is writable for us
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=SHARED_DIR))
    init = run_dir / "init"
    shutil.copyfile(HERE / "init.sh", init)
    init.chmod(0o755)
    (run_dir / "modules.txt").write_text(
        "".join(f"{m}\n" for m in resolve_modules(kit.module_dir, GUEST_MODULES)))
    (run_dir / "rw_dirs.txt").write_text("".join(f"{d}\n" for d in writable_dirs(cwd, rw_dirs)))
    (run_dir / "config.sh").write_text(
        f"BB={shlex.quote(str(kit.busybox))}\nIP={shlex.quote(str(kit.ip))}\n"
        f"RMEM={RMEM_BYTES}\n")
    (run_dir / "cmd.sh").write_text(command_script(cmd, cwd, guest_env(env, cwd), run_dir))

    argv = [str(kit.linux), f"mem={mem}", "root=/dev/root", "rootfstype=hostfs",
            "rootflags=/", "ro", f"init={init}", "con=null", "con0=fd:0,fd:1",
            f"umid=uprise-{run_dir.name}", f"uml_dir={run_dir}/uml", "loglevel=4",
            # The raid6 speed test (for btrfs raid56, never used here) costs ~0.9 s a boot.
            "initcall_blacklist=raid6_select_algo"]
    _prune_old_runs()
    # Hold a lock from choosing a CPU until the guest runs, so that guests started at the
    # same moment see each other and spread over the CPUs.
    uml_env = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG")}
    uml_env["LD_PRELOAD"] = str(kit.shim)
    uml_env["TMPDIR"] = "/dev/shm" if os.path.isdir("/dev/shm") else "/tmp"  # guest RAM file
    with open(SHARED_DIR / ".cpu-lock", "a") as lock, open(run_dir / "uml.log", "wb") as log:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cpu = pick_cpu() if cpu is None else cpu
        pin = None if cpu < 0 else (lambda: os.sched_setaffinity(0, {cpu}))
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                    env=uml_env, cwd=run_dir, start_new_session=True,
                                    preexec_fn=pin)
        except OSError as exc:
            raise VcanError(f"cannot start {kit.linux}: {exc}") from None
    tails = [_Tail(run_dir / "stdout", stdout), _Tail(run_dir / "stderr", stderr)]
    boot_s = None
    # A CI job killed with SIGTERM must not leave the guest running: turn it into an
    # exception so the cleanup below kills the guest's process group.
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        while True:
            done = proc.poll() is not None
            if boot_s is None and (run_dir / "ready").exists():
                boot_s = time.monotonic() - t0
            for t in tails:
                t.pump()
            if done:
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                _kill_group(proc)
                if not keep:  # the command's fault, not the guest's: nothing to debug here
                    shutil.rmtree(run_dir, ignore_errors=True)
                raise VcanError(f"UML guest timed out after {timeout:g} s")
            time.sleep(0.02 if boot_s is None else 0.05)
    except BaseException as exc:
        _kill_group(proc)
        if not keep and not isinstance(exc, VcanError):  # interrupted: nothing to debug
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    _kill_group(proc)  # reap any helper left behind
    status = run_dir / "status"
    if not status.exists():
        err = run_dir / "init-error"
        if err.exists():
            raise VcanError(f"UML guest setup failed: {err.read_text().strip()} "
                            f"(log: {run_dir}/uml.log)")
        last = [ln for ln in (run_dir / "uml.log").read_text(errors="replace").splitlines() if ln]
        raise VcanError(f"UML guest stopped without an exit status (exit {proc.returncode}): "
                        f"{last[-1] if last else 'empty log'} (log: {run_dir}/uml.log)")
    code = int(status.read_text().strip() or 125)
    result = RunResult(code, "uml", boot_s, time.monotonic() - t0, run_dir if keep else None)
    if not keep:
        shutil.rmtree(run_dir, ignore_errors=True)
    return result


def run(cmd: Sequence[str], cwd: str | None = None, env: Mapping[str, str] | None = None, *,
        mode: str = "auto", stdout: BinaryIO | None = None, stderr: BinaryIO | None = None,
        **uml_kw) -> RunResult:
    """Run ``cmd`` where vcan0 works: natively if the kernel can, else in a UML guest.

    ``stdout``/``stderr`` are binary sinks (None discards). ``mode``: auto, native, uml.
    ``uml_kw`` go to :func:`run_uml`; a native run honours only ``timeout``.
    """
    if not cmd:
        raise VcanError("no command given (usage: hil vcan-run [options] -- CMD ARGS...)")
    if mode not in ("auto", "native", "uml"):
        raise VcanError(f"mode must be auto, native or uml, not {mode!r}")
    cwd = os.path.realpath(cwd or os.getcwd())
    if not os.path.isdir(cwd):
        raise VcanError(f"--cwd {cwd}: not a directory")
    env = dict(os.environ if env is None else env)
    if mode == "native" or (mode == "auto" and native_vcan()):
        if not native_vcan():
            raise VcanError("vcan0 is not available in the running kernel "
                            "(try: modprobe vcan; ip link add dev vcan0 type vcan)")
        t0 = time.monotonic()
        timeout = uml_kw.get("timeout")
        try:
            proc = subprocess.Popen(list(cmd), cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    start_new_session=True)
        except OSError as exc:
            # Same answer as the guest's shell gives: 127 not found, 126 not executable.
            if stderr is not None:
                stderr.write(f"vcan-run: {cmd[0]}: {exc.strerror}\n".encode())
                stderr.flush()
            code = 127 if isinstance(exc, FileNotFoundError) else 126
            return RunResult(code, "native", None, time.monotonic() - t0)
        try:
            finished = _pipe_both(proc, stdout, stderr, None if timeout is None else t0 + timeout)
        except BaseException:
            _kill_group(proc)
            raise
        if not finished:
            _kill_group(proc)
            raise VcanError(f"command timed out after {timeout:g} s")
        return RunResult(proc.wait(), "native", None, time.monotonic() - t0)
    return run_uml(cmd, cwd, env, stdout=stdout, stderr=stderr, **uml_kw)


def _pipe_both(proc: subprocess.Popen, stdout, stderr, deadline: float | None) -> bool:
    """Copy a child's two pipes to the sinks as data arrives; False if the deadline passed."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ, stdout)
    sel.register(proc.stderr, selectors.EVENT_READ, stderr)
    while sel.get_map():
        wait = None if deadline is None else deadline - time.monotonic()
        if wait is not None and wait <= 0:
            return False
        for key, _ in sel.select(wait):
            data = os.read(key.fd, 65536)
            if not data:
                sel.unregister(key.fileobj)
                key.fileobj.close()
            elif key.data is not None:
                key.data.write(data)
                key.data.flush()
    return True
