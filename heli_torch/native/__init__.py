"""heli_torch's native layer: the C kernels, one build, one cache, one switch.

The hot loops of the library are small C functions (``src/*.c``, shipped as package
data), compiled with the system C compiler on first use and called through ctypes on
raw tensor pointers; the torch code of each caller is the reference and the fallback
(another device, autograd, no compiler, native code off, or measured slower here):

============  ============================================  ===================================
kernel        C source                                      caller (torch fallback)
============  ============================================  ===================================
``crude``     ``crude.c`` (RK4 step, central differences,   :mod:`heli_torch.dynamics.fast`
              closed-loop rollout)
``lqr``       ``lqr.c`` (LQ backward pass, box QPs)         :mod:`heli_torch.control._native`
``kalman``    ``kalman.c`` + ``kalman_impl.h``              :mod:`heli_torch.inference._kalman_native`
              (information filter + RTS)
``align``     ``align.c`` + ``align_impl.h``                :mod:`heli_torch.inference._align_kernels`
              (hard DP, soft-DTW)
============  ============================================  ===================================

Why C through ctypes and not ``torch.library`` ops built with
``torch.utils.cpp_extension``: a C++ extension includes the torch headers, and its first
build (``load_inline``, a one-line op) took 137.7 s on the 2-core development machine
(busy), against 0.4-4 s per kernel here; every user and every fresh CI run would pay it
on first use. The
dispatch to the torch code for CUDA and autograd is a Python test per call (a few
hundred ns), which the kernels' callers already do.

**Switch.** ``HELI_TORCH_NATIVE``: ``0`` / ``off``: no native code at all (every kernel
runs its torch code); ``auto`` (default, also ``1``): native where it runs *and* was
measured faster than the torch code on this machine (:func:`choice`); ``on``: native
wherever it runs, unmeasured. Per kernel, e.g. ``HELI_TORCH_NATIVE=kalman=torch,align=on``
(the others ``auto``). ``HELI_TORCH_NO_KERNELS=1``, the alignment kernels' former
switch, is read as ``HELI_TORCH_NATIVE=0``.

**Targets.** ``HELI_TORCH_NATIVE_TARGET``: ``native`` (default: ``-march=native``, the
library keyed to this CPU's model and feature flags), ``x86-64-v3`` (AVX2, FMA),
``x86-64-v2`` (SSE4.2) or ``generic`` (the compiler's default). The benchmarks build
and time every target in one run (:func:`override`).

**Threads.** :func:`threads`: how many threads a kernel may use (the smoother uses up to
2): :func:`set_threads`, else ``HELI_TORCH_NATIVE_THREADS``, else the CPUs this process
may run on. A count that is set (:func:`threads_fixed`) is used as given; by default
the smoother picks one or two per call from its own timings (``_kalman_native.
ThreadChooser``). Independent of torch's intra-op threads (``torch.set_num_threads``),
which train.py keeps at 1 because torch's small ops only lose by more.

**Cache.** ``$HELI_TORCH_CACHE/native``, else ``$XDG_CACHE_HOME/heli_torch/native``,
else ``~/.cache/heli_torch/native``: created 0700 and used only while the directory is
a real directory owned by this user with no access for group or others, and every
directory above it is owned by this user or root and writable by no one else (or
sticky, like /tmp); an existing directory of ours that is not group/other-writable is
tightened to 0700. Otherwise a private directory of this process (``mkdtemp``, 0700,
removed at exit) is used; if none can be made, the torch code runs. Never a shared
or predictable path.

**Verification.** Each library ``<kernel>-<target>-<key>.so`` has a manifest
``.json`` written after its build: the sha256 of its sources, the flags, the
compiler's path and version, the target's CPU identity and the sha256 of the .so.
Before a cached library is opened (dlopen runs its constructors) the manifest must
match what this process would build, both files must be regular files owned by this
user and writable by no one else, and the .so's sha256 must equal the manifest's. A
library that fails is not loaded: it is rebuilt (with a warning naming it).

**Timeouts.** A compile runs at most ``HELI_TORCH_NATIVE_TIMEOUT`` seconds (default
120); a failed or timed-out build warns once and that kernel runs its torch code for
the rest of the process.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import importlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = [
    "KERNELS",
    "TARGETS",
    "Kernel",
    "cache_dir",
    "choice",
    "enabled",
    "get",
    "library",
    "mode",
    "override",
    "register_probe",
    "set_threads",
    "status",
    "target",
    "threads",
    "threads_fixed",
]

FORMAT = 1  # of the manifest and the cache key: bump to invalidate every cached library
SRC = Path(__file__).resolve().parent / "src"
_I, _I64, _D, _F, _P = ctypes.c_int, ctypes.c_int64, ctypes.c_double, ctypes.c_float, ctypes.c_void_p


@dataclass(frozen=True)
class Kernel:
    """One native library: its C sources (and the headers they include) in ``src/``,
    optimisation flags, link libraries, ctypes signatures ``{name: (restype, argtypes)}``.
    ``variants``: extra (flags, libs) tried in order until one builds (e.g. with glibc's
    vector math library first, without it second). ``probe_module``: the module that
    registers the kernel's dispatcher probe (:func:`register_probe`), imported by
    :func:`choice` if the probe is not registered yet (the kernels' Python glue is
    imported lazily, so the first ``choice`` may come before it)."""

    name: str
    sources: tuple[str, ...]
    headers: tuple[str, ...]
    flags: tuple[str, ...]
    signatures: dict = field(hash=False, compare=False)
    variants: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (((), ("-lm",)),)
    native_flags: tuple[str, ...] = ()  # added for the native target only
    text: str | None = None  # the C source itself instead of ``sources`` (see :func:`load_source`)
    probe_module: str | None = None


def _align_signatures():
    sig = {}
    P, I = _P, _I64
    for sfx, real in (("f64", _D), ("f32", _F)):
        sig[f"hard_dp_{sfx}"] = (real, [P, I, P, I, I, I, P, P, P, P, P, P, P, I, P])
        sig[f"soft_forward_{sfx}"] = (None, [P, I, I, I, I, P, P, real, P, P, P, I, P, P])
        sig[f"soft_backward_{sfx}"] = (None, [P, I, I, I, I, P, real, P, P, P, P, P, I, P, P])
    return sig


KERNELS: dict[str, Kernel] = {
    # -ffp-contract=off: no fused multiply-adds, the rounding of the torch code
    "crude": Kernel(
        "crude", ("crude.c",), ("ht_simd.h",), ("-O2", "-ffp-contract=off"),
        {**{f"rollout_{s}": (None, [_I] * 8 + [_D] * 2 + [_P] * 13) for s in ("f64", "f32")},
         **{f"linearize_{s}": (None, [_I] * 7 + [_D] * 3 + [_P] * 9) for s in ("f64", "f32")},
         **{f"step_{s}": (None, [_I] * 5 + [_D] * 2 + [_P] * 5) for s in ("f64", "f32")}},
        probe_module="heli_torch.dynamics.fast",
    ),  # fmt: skip
    "lqr": Kernel(
        "lqr", ("lqr.c",), ("ht_simd.h",), ("-O2", "-ffp-contract=off"),
        {f"backward_{s}": (None, [_I] * 5 + [_D] + [_P] * 10) for s in ("f64", "f32")},
        probe_module="heli_torch.control._native",
    ),
    # -mtune=generic on the native target: GCC's Zen 3 tuning (what -march=native implies
    # there) made the smoother 1.2x slower than the same AVX2 code tuned generically,
    # the x86-64-v3 build (36.9-37.3 against 30.6-31.0 us per step, AMD EPYC; README
    # "Kalman smoother"); -fno-tree-loop-distribute-patterns: GCC otherwise turns the
    # row copies (~300 of 37 elements per step) into memcpy calls, 15 % of the x86-64-v2
    # build's time in a profile (E-step problem: 41.5 -> 40.2 us per step, v3 27.9 -> 25.1)
    "kalman": Kernel(
        "kalman", ("kalman.c",), ("kalman_impl.h", "ht_simd.h"),
        ("-O3", "-fno-math-errno", "-funroll-loops", "-fno-tree-loop-distribute-patterns", "-pthread"),
        {**{f"info_smoother_{s}": (None, [_I] * 4 + [_P] * 14) for s in ("f64", "f32")},
         "kalman_vector_bytes": (_I, [])},
        native_flags=("-mtune=generic",),
        probe_module="heli_torch.inference._kalman_native",
    ),  # fmt: skip
    "align": Kernel(
        "align", ("align.c",), ("align_impl.h", "ht_simd.h"), ("-O3", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math"),
        _align_signatures(),
        variants=((("-DHT_MVEC",), ("-lm", "-lmvec")), ((), ("-lm",))),
        native_flags=("-mprefer-vector-width=512",),
        probe_module="heli_torch.inference._align_kernels",
    ),
}

TARGETS: dict[str, tuple[str, ...]] = {
    "native": ("-march=native",),
    "x86-64-v3": ("-march=x86-64-v3",),
    "x86-64-v2": ("-march=x86-64-v2",),
    "generic": (),
}

_OFF = ("0", "off", "false", "no")
_ON = ("on", "force", "native")
_AUTO = ("", "1", "auto", "true", "yes")

_lock = threading.RLock()
_libs: dict[tuple[str, str], ctypes.CDLL | None] = {}
_key_locks: dict[tuple[str, str], threading.Lock] = {}
_failed: dict[tuple[str, str], str] = {}
_choices: dict[tuple[str, str], dict] = {}
_probes: dict[str, Callable] = {}
_override: dict = {}
_override_version = [0]
_probing: set[str] = set()  # kernels being measured now (get() hands their library out unconditionally)
_private: list[Path] = []  # this process's private build directory, if it needed one
_cache: list[Path | None] = []  # the verified cache directory (computed once per process)


# ----------------------------------------------------------------------------- the switch


_parsed: dict = {}


def _parse_mode() -> tuple[str, dict[str, str]]:
    env = _env_snapshot()[:2]
    if env not in _parsed:
        _parsed.clear()
        raw, nk = (x.decode() if isinstance(x, bytes) else x for x in env)
        _parsed[env] = _parse("auto" if raw is None else raw, nk or "")
    return _parsed[env]


def _parse(raw: str, no_kernels: str) -> tuple[str, dict[str, str]]:
    if no_kernels not in ("", "0"):
        return "off", {}
    raw = raw.strip().lower()
    default, per = "auto", {}
    for part in filter(None, (p.strip() for p in raw.split(","))):
        name, eq, val = part.partition("=")
        if not eq:
            val, name = name, ""
        m = "off" if val in _OFF or val == "torch" else "on" if val in _ON else "auto" if val in _AUTO else None
        if m is None or (name and name not in KERNELS):
            raise ValueError(
                f"HELI_TORCH_NATIVE={raw!r}: expected 0/off, auto, on, or KERNEL=torch|auto|on with KERNEL in {sorted(KERNELS)}"
            )
        if name:
            per[name] = m
        else:
            default = m
    return default, per


def mode(name: str | None = None) -> str:
    """``"off"``, ``"auto"`` or ``"on"`` for kernel ``name`` (or the default): the
    :func:`override` in force, else ``HELI_TORCH_NATIVE``."""
    if "mode" in _override:
        return _override["mode"]
    default, per = _parse_mode()
    return per.get(name, default) if name else default


def enabled() -> bool:
    """Whether native code may run at all (``HELI_TORCH_NATIVE`` not 0)."""
    default, per = _parse_mode() if "mode" not in _override else (_override["mode"], {})
    return default != "off" or any(m != "off" for m in per.values())


def target() -> str:
    """The build target in force: :func:`override`, else ``HELI_TORCH_NATIVE_TARGET``,
    else ``native``."""
    t = _override.get("target") or os.environ.get("HELI_TORCH_NATIVE_TARGET", "native").strip() or "native"
    if t not in TARGETS:
        raise ValueError(f"HELI_TORCH_NATIVE_TARGET={t!r}: expected one of {list(TARGETS)}")
    return t


_threads: int | None = None


def set_threads(n: int | None) -> None:
    """Threads the native kernels may use (>= 1), or None: ``HELI_TORCH_NATIVE_THREADS``,
    else the CPUs this process may run on."""
    global _threads
    if n is not None and (isinstance(n, bool) or int(n) != n or n < 1):
        raise ValueError(f"native threads: expected an integer >= 1 or None, got {n!r}")
    _threads = None if n is None else int(n)


def threads_fixed() -> bool:
    """Whether the thread count is set (:func:`set_threads` or ``HELI_TORCH_NATIVE_THREADS``)
    rather than the default, which leaves a kernel free to use fewer where it measures
    that they are faster."""
    return _threads is not None or bool(os.environ.get("HELI_TORCH_NATIVE_THREADS", "").strip())


def threads() -> int:
    """Threads the native kernels may use: :func:`set_threads`, else
    ``HELI_TORCH_NATIVE_THREADS``, else the CPUs this process may run on (its affinity)."""
    if _threads is not None:
        return _threads
    raw = os.environ.get("HELI_TORCH_NATIVE_THREADS", "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"HELI_TORCH_NATIVE_THREADS={raw!r}: expected an integer >= 1")
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def override(target: str | None = None, mode: str | None = None):
    """Within the block, build and dispatch for ``target`` and/or use ``mode``
    (``"off"``, ``"auto"``, ``"on"``) for every kernel, whatever the environment says
    (the benchmarks time each target in one run this way). Not thread-safe."""
    if target is not None and target not in TARGETS:
        raise ValueError(f"target must be one of {list(TARGETS)}, got {target!r}")
    if mode is not None and mode not in ("off", "auto", "on"):
        raise ValueError(f"mode must be 'off', 'auto' or 'on', got {mode!r}")
    saved = dict(_override)
    if target is not None:
        _override["target"] = target
    if mode is not None:
        _override["mode"] = mode
    _override_version[0] += 1
    try:
        yield
    finally:
        _override.clear()
        _override.update(saved)
        _override_version[0] += 1


# ----------------------------------------------------------------------------- the cache


def _strict_dir(path: Path, create: bool) -> bool:
    """Whether ``path`` is a directory only this user can reach (see the module
    docstring), creating it 0700 if asked and tightening our own 0755 one."""
    euid = os.geteuid()
    if create:
        try:
            path.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError:
            return False
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != euid:
        return False
    if st.st_mode & 0o077:
        if st.st_mode & 0o022:  # someone else could have written into it
            return False
        try:
            os.chmod(path, 0o700)
        except OSError:
            return False
    for parent in path.resolve().parents:  # nobody else may replace a directory above it
        try:
            ps = os.stat(parent)
        except OSError:
            return False
        if ps.st_uid not in (0, euid) or (ps.st_mode & 0o022 and not ps.st_mode & stat.S_ISVTX):
            return False
    return True


def _cache_root() -> Path | None:
    root = os.environ.get("HELI_TORCH_CACHE")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        home = os.path.expanduser("~")
        if xdg and os.path.isabs(xdg):
            root = os.path.join(xdg, "heli_torch")
        elif home and home != "~" and os.path.isabs(home):
            root = os.path.join(home, ".cache", "heli_torch")
        else:
            return None
    return Path(root) / "native"


def _private_dir() -> Path | None:
    if not _private:
        try:
            d = Path(tempfile.mkdtemp(prefix="heli_torch_native_"))  # 0700, unpredictable name
        except OSError:
            return None
        atexit.register(shutil.rmtree, d, True)
        _private.append(d)
    return _private[0]


def cache_dir() -> Path | None:
    """The verified private cache directory (see the module docstring), else this
    process's private directory, else None (no native code)."""
    with _lock:
        if not _cache:
            root = _cache_root()
            ok = root is not None and _strict_dir(root.parent, create=True) and _strict_dir(root, create=True)
            _cache.append(root if ok else None)
        return _cache[0] if _cache[0] is not None else _private_dir()


def _trusted_file(path: Path) -> bool:
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid() and not st.st_mode & 0o022


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------- the build

_cc_info: list = []


def compiler() -> tuple[str, str] | None:
    """``(path, version line)`` of the C compiler (``$CC``, else cc, gcc, clang), or None."""
    with _lock:
        if not _cc_info:
            cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
            info = None
            if cc:
                path = shutil.which(cc) or cc
                try:
                    res = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30)
                    if res.returncode == 0:
                        info = (os.path.realpath(path), (res.stdout.splitlines() or [""])[0].strip())
                except (OSError, subprocess.SubprocessError):
                    info = None
            _cc_info.append(info)
        return _cc_info[0]


def _cpu_identity() -> str:
    """What a ``-march=native`` library is keyed to: this CPU's model name and feature
    flags (/proc/cpuinfo), else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            block = f.read().split("\n\n")[0].splitlines()
        info = [ln for ln in block if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        if info:
            return "\n".join(info)
    except OSError:
        pass
    import platform

    return platform.machine() + " " + platform.processor()


def _timeout() -> float:
    try:
        return max(1.0, float(os.environ.get("HELI_TORCH_NATIVE_TIMEOUT", "120")))
    except ValueError:
        raise ValueError(
            f"HELI_TORCH_NATIVE_TIMEOUT={os.environ['HELI_TORCH_NATIVE_TIMEOUT']!r}: expected seconds"
        ) from None


def _spec(kernel: Kernel, tgt: str, variant: int, cc: tuple[str, str]) -> dict:
    """What a build is: the manifest's fields except the .so's hash."""
    extra, libs = kernel.variants[variant]
    flags = [*kernel.flags, *TARGETS[tgt], *(kernel.native_flags if tgt == "native" else ()), *extra]
    src = hashlib.sha256()
    if kernel.text is not None:
        src.update(kernel.text.encode())
    for f in (*kernel.sources, *kernel.headers):
        src.update(f.encode() + b"\0" + (SRC / f).read_bytes() + b"\0")
    return {
        "format": FORMAT,
        "kernel": kernel.name,
        "target": tgt,
        "variant": variant,
        "source_sha256": src.hexdigest(),
        "flags": flags,
        "libs": list(libs),
        "compiler": cc[0],
        "compiler_version": cc[1],
        "cpu": _cpu_identity() if tgt == "native" else "",
        "platform": sys.platform,
    }


def _paths(spec: dict, directory: Path) -> tuple[Path, Path]:
    key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]
    stem = f"{spec['kernel']}-{spec['target']}-{key}"
    return directory / f"{stem}.so", directory / f"{stem}.json"


def _verified(so: Path, manifest: Path, spec: dict) -> tuple[bool, str]:
    """Whether the cached library may be opened, and why not."""
    if not so.exists() and not manifest.exists():
        return False, ""
    if not (_trusted_file(so) and _trusted_file(manifest)):
        return False, "not a regular file of this user writable by no one else"
    try:
        m = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return False, "unreadable manifest"
    if not isinstance(m, dict) or {k: m.get(k) for k in spec} != spec:
        return False, "manifest does not match the sources, flags, compiler or CPU"
    if m.get("so_sha256") != _sha256_file(so):
        return False, "sha256 differs from its manifest"
    return True, ""


def _compile(kernel: Kernel, spec: dict, directory: Path) -> Path:
    """Build into ``directory`` (private): the .so, then its manifest. Raises on failure."""
    cc = spec["compiler"]
    so, manifest = _paths(spec, directory)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
        out = Path(tmp) / so.name
        sources = [str(SRC / s) for s in kernel.sources]
        if kernel.text is not None:
            (Path(tmp) / f"{kernel.name}.c").write_text(kernel.text)
            sources.append(str(Path(tmp) / f"{kernel.name}.c"))
        cmd = [cc, *spec["flags"], "-fPIC", "-shared", "-I", str(SRC), "-o", str(out), *sources, *spec["libs"]]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=_timeout())
        if res.returncode != 0:
            raise RuntimeError(res.stderr.strip()[-800:] or f"{cc} exited with {res.returncode}")
        os.chmod(out, 0o700)
        info = dict(spec, so_sha256=_sha256_file(out), built=time.strftime("%Y-%m-%dT%H:%M:%S"))
        tmp_manifest = Path(tmp) / manifest.name
        tmp_manifest.write_text(json.dumps(info, indent=1))
        os.chmod(tmp_manifest, 0o600)
        os.replace(out, so)  # atomic; a reader checks the .so against the manifest
        os.replace(tmp_manifest, manifest)
    return so


def _open(kernel: Kernel, path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    for fname, (restype, argtypes) in kernel.signatures.items():
        fn = getattr(lib, fname)
        fn.restype = restype
        fn.argtypes = argtypes
    return lib


def _load(kernel: Kernel, tgt: str) -> ctypes.CDLL | None:
    cc = compiler()
    directory = cache_dir()
    if cc is None or directory is None:
        return None
    errors = []
    for variant in range(len(kernel.variants)):
        spec = _spec(kernel, tgt, variant, cc)
        so, manifest = _paths(spec, directory)
        ok, why = _verified(so, manifest, spec)
        if ok:
            return _open(kernel, so)
        if why:
            warnings.warn(f"heli_torch: cached native library {so} refused ({why}); rebuilding", stacklevel=3)
        try:
            return _open(kernel, _compile(kernel, spec, directory))
        except subprocess.TimeoutExpired:
            errors.append(f"compile timed out after {_timeout():.0f} s (HELI_TORCH_NATIVE_TIMEOUT)")
            break
        except (OSError, RuntimeError, AttributeError) as err:
            errors.append(str(err))
    raise RuntimeError("; ".join(errors))


def load_source(name: str, source: str, signatures: dict, flags: tuple[str, ...] | None = None) -> ctypes.CDLL | None:
    """Build and load C ``source`` given as a string through the same build, cache,
    verification and switch as the packaged kernels (for code outside this package:
    :func:`heli_torch.dynamics.fast.load_native`), for the target in force;
    ``signatures {function: argtypes}`` (return type void); ``flags`` the optimisation
    flags (default ``-O2 -ffp-contract=off``; a ``-march`` in them replaces the
    target's). None where native code is off or it cannot be built (warned once)."""
    flags = ("-O2", "-ffp-contract=off") if flags is None else tuple(flags)
    if mode(name) == "off" or mode() == "off":
        return None
    tgt = "generic" if any(f.startswith(("-march=", "-mcpu=")) for f in flags) else target()
    kname = f"src-{name}-" + hashlib.sha256(source.encode()).hexdigest()[:12]
    key = (kname, tgt)
    with _lock:
        if key not in _libs:
            kernel = Kernel(kname, (), (), flags, {f: (None, list(a)) for f, a in signatures.items()}, text=source)
            try:
                _libs[key] = _load(kernel, tgt)
            except RuntimeError as err:
                _failed[key] = str(err)
                warnings.warn(f"heli_torch: native {name} not built, using torch: {err}", stacklevel=3)
                _libs[key] = None
        return _libs[key]


def library(name: str, target: str | None = None) -> ctypes.CDLL | None:
    """The compiled library of kernel ``name`` for ``target`` (default :func:`target`),
    built or loaded from the cache once per process; None where native code is off
    for it, there is no compiler or private directory, or the build failed (warned
    once). The ``native`` target falls back to ``generic`` where the compiler refuses
    ``-march=native``. No dispatch choice: see :func:`get`."""
    if name not in KERNELS:
        raise ValueError(f"unknown native kernel {name!r}; expected one of {sorted(KERNELS)}")
    if mode(name) == "off":
        return None
    tgt = target or globals()["target"]()
    key = (name, tgt)
    if key in _libs:
        return _libs[key]
    with _lock:  # one lock per library, so that different ones can build at once
        klock = _key_locks.setdefault(key, threading.Lock())
    with klock:
        if key not in _libs:
            lib = None
            try:
                lib = _load(KERNELS[name], tgt)
            except RuntimeError as err:
                if tgt == "native":
                    try:
                        lib = _load(KERNELS[name], "generic")
                    except RuntimeError:
                        pass
                if lib is None:
                    _failed[key] = str(err)
                    warnings.warn(f"heli_torch: native {name} ({tgt}) not built, using torch: {err}", stacklevel=2)
            _libs[key] = lib
    return _libs[key]


# ----------------------------------------------------------------------------- the dispatcher


def register_probe(name: str, probe: Callable[[], tuple[float, float]]) -> None:
    """Register ``probe() -> (native_seconds, torch_seconds)`` for kernel ``name``: the
    same work on both paths at a size its callers run (while it runs, :func:`get`
    returns the library unconditionally, so the probe may call the kernel's usual entry
    point)."""
    _probes[name] = probe


def _choices_file() -> Path | None:
    d = cache_dir()
    return None if d is None else d / "choices.json"


def _read_choices(path: Path) -> dict:
    if not _trusted_file(path):
        return {}
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_choice(path: Path, key: str, entry: dict) -> None:
    data = _read_choices(path)
    data[key] = entry
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".choices-")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
    except OSError:
        pass


def _choice_key(name: str, tgt: str) -> str:
    cc = compiler() or ("", "")
    ident = json.dumps([FORMAT, name, tgt, _spec(KERNELS[name], tgt, 0, cc)["source_sha256"], cc, _cpu_identity()])
    return f"{name}:{tgt}:" + hashlib.sha256(ident.encode()).hexdigest()[:20]


def choice(name: str, target: str | None = None) -> dict:
    """The dispatcher's pick for kernel ``name`` on this machine: ``{"use": "native" |
    "torch", "why": ..., "native_s", "torch_s"}``. In ``auto`` mode it is measured once
    per machine, target, compiler and source by the kernel's probe (native not slower
    than torch: native) and cached in ``choices.json`` of the cache directory."""
    tgt = target or globals()["target"]()
    m = mode(name)
    if m == "off":
        return {"use": "torch", "why": "HELI_TORCH_NATIVE off"}
    if library(name, tgt) is None:
        return {"use": "torch", "why": _failed.get((name, tgt), "no compiler or private directory")}
    if m == "on":
        return {"use": "native", "why": "HELI_TORCH_NATIVE on"}
    key = (name, tgt)
    if key in _choices:
        return _choices[key]
    if name not in _probes and KERNELS[name].probe_module:
        # its glue registers the probe on import: without this, a choice asked before that
        # import (bench_smoother.py asked before the first smoother call) was "native, no
        # probe registered", kept for the process. Imported outside the lock, so that an
        # import running in another thread cannot wait on it.
        importlib.import_module(KERNELS[name].probe_module)
    with _lock:
        if key in _choices:
            return _choices[key]
        path, ckey = _choices_file(), _choice_key(name, tgt)
        entry = _read_choices(path).get(ckey) if path is not None else None
        if not (isinstance(entry, dict) and entry.get("use") in ("native", "torch")):
            probe = _probes.get(name)
            if probe is None:
                entry = {"use": "native", "why": "no probe registered"}
            else:
                _probing.add(name)
                try:
                    with override(target=tgt):
                        t_native, t_torch = probe()
                finally:
                    _probing.discard(name)
                use = "native" if t_native <= t_torch else "torch"
                entry = {"use": use, "why": f"measured {t_native * 1e3:.3f} ms native, {t_torch * 1e3:.3f} ms torch",
                         "native_s": t_native, "torch_s": t_torch, "measured": time.strftime("%Y-%m-%dT%H:%M:%S")}  # fmt: skip
                if path is not None:
                    _write_choice(path, ckey, entry)
        _choices[key] = entry
        return entry


_fast: dict = {}  # (name, environment, override version) -> (library or None,)


_ENV_DATA = getattr(os.environ, "_data", None) if os.name == "posix" else None
if not isinstance(_ENV_DATA, dict):
    _ENV_DATA = None


def _env_snapshot() -> tuple:
    """The switch variables, read fast: ``os.environ.get`` of a missing key raises and
    catches a KeyError (~5-15 us on a busy machine); the POSIX mapping underneath is
    read directly where it is there (it is what ``os.environ[...] = ...`` updates)."""
    d = _ENV_DATA
    if d is not None:
        return d.get(b"HELI_TORCH_NATIVE"), d.get(b"HELI_TORCH_NO_KERNELS"), d.get(b"HELI_TORCH_NATIVE_TARGET")
    g = os.environ.get
    return g("HELI_TORCH_NATIVE"), g("HELI_TORCH_NO_KERNELS"), g("HELI_TORCH_NATIVE_TARGET")


def get(name: str) -> ctypes.CDLL | None:
    """The library a caller of kernel ``name`` should use now, or None: run the torch
    code (native off, unavailable, or measured slower here: :func:`choice`). Called on
    every kernel call: after the first, three environment lookups and a dict lookup."""
    env = _env_snapshot()
    key = (name, env, _override_version[0])
    hit = _fast.get(key)
    if hit is not None and not _probing:
        return hit[0]
    if name in _probing:
        return library(name)
    lib = library(name)
    if lib is not None and choice(name)["use"] != "native":
        lib = None
    if len(_fast) > 256:
        _fast.clear()
    _fast[key] = (lib,)
    return lib


def status() -> dict:
    """What the native layer does here, for benchmarks and bug reports."""
    cc = compiler()
    d = cache_dir()
    return {
        "mode": mode(),
        "target": target(),
        "compiler": None if cc is None else f"{cc[0]} ({cc[1]})",
        "cache": None if d is None else str(d),
        "private": bool(_private) and d == _private[0],
        "failed": dict(_failed),
        "choices": {f"{k[0]}:{k[1]}": v for k, v in _choices.items()},
    }


def _forget() -> None:
    """Drop what this process loaded, chose and found (tests use it after changing the
    environment); the libraries stay mapped."""
    with _lock:
        _libs.clear()
        _fast.clear()
        _failed.clear()
        _choices.clear()
        _cache.clear()
        _cc_info.clear()
