"""The native layer (heli_torch.native): the private cache, the verification of cached
libraries before they are opened, the one switch, compile timeouts, the dispatcher,
and every build target against the torch reference."""

from __future__ import annotations

import ctypes
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from heli_torch import native

HAS_CC = native.compiler() is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="no C compiler")


TINY = native.Kernel("tiny", (), (), ("-O0",), {"tiny_answer": (ctypes.c_int, [])},
                     text="int tiny_answer(void) { return 42; }\n")  # fmt: skip


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """A cache under tmp_path (HELI_TORCH_CACHE), a tiny kernel ``tiny`` (quick to
    build) beside the real ones, and a process state that forgets what was loaded,
    chosen and found; restored afterwards."""
    monkeypatch.setitem(native.KERNELS, "tiny", TINY)
    monkeypatch.setenv("HELI_TORCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("HELI_TORCH_NATIVE", raising=False)
    monkeypatch.delenv("HELI_TORCH_NO_KERNELS", raising=False)
    monkeypatch.delenv("HELI_TORCH_NATIVE_TARGET", raising=False)
    native._forget()
    monkeypatch.setattr(native, "_private", [])
    yield tmp_path
    native._forget()


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def _libfile(name: str, directory: Path) -> tuple[Path, Path]:
    spec = native._spec(native.KERNELS[name], native.target(), 0, native.compiler())
    return native._paths(spec, directory)


# ----------------------------------------------------------------------------- the cache


@needs_cc
def test_cache_is_private_and_libraries_carry_a_manifest(fresh):
    lib = native.library("tiny")
    assert lib is not None and lib.tiny_answer() == 42
    d = native.cache_dir()
    assert d == fresh / "cache" / "native"
    assert _mode(d) == 0o700 and _mode(d.parent) == 0o700 and os.lstat(d).st_uid == os.geteuid()
    so, manifest = _libfile("tiny", d)
    assert so.is_file() and not _mode(so) & 0o077 and not _mode(manifest) & 0o077
    m = json.loads(manifest.read_text())
    assert m["so_sha256"] == native._sha256_file(so)
    assert m["compiler"] == native.compiler()[0] and m["target"] == native.target() and m["flags"]
    assert list((d).glob(".build-*")) == []  # no build leftovers


@needs_cc
def test_an_existing_group_writable_or_foreign_cache_is_not_used(fresh, monkeypatch):
    root = fresh / "cache"
    (root / "native").mkdir(parents=True)
    os.chmod(root / "native", 0o777)  # anyone could have planted files in it
    d = native.cache_dir()
    assert d is not None and d != root / "native"
    assert d.name.startswith("heli_torch_native_") and _mode(d) == 0o700  # a private directory of this process
    assert native.library("tiny") is not None and next(d.glob("tiny-*.so"))
    native._forget()
    # our own directory that nobody else can write is tightened to 0700 and used
    os.chmod(root / "native", 0o755)
    assert native.cache_dir() == root / "native" and _mode(root / "native") == 0o700
    if os.geteuid() == 0:  # owned by someone else: refused, whatever its mode
        native._forget()
        os.chown(root / "native", 65534, 65534)
        assert native.cache_dir() != root / "native"


def test_no_writable_home_gives_a_private_directory_not_a_shared_path(fresh, monkeypatch):
    monkeypatch.delenv("HELI_TORCH_CACHE")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", "/dev/null")
    d = native.cache_dir()
    assert d is not None and d.name.startswith("heli_torch_native_")
    assert _mode(d) == 0o700 and os.lstat(d).st_uid == os.geteuid()
    assert native.cache_dir() == d  # one per process


@needs_cc
@pytest.mark.parametrize("attack", ["planted", "corrupt", "manifest", "symlink", "writable"])
def test_a_planted_or_corrupt_library_is_refused(fresh, attack):
    """A library that is not what this process built is never opened (its constructor
    would run): it is rebuilt, with a warning naming it."""
    d = native.cache_dir()
    spec = native._spec(TINY, native.target(), 0, native.compiler())
    # built with its manifest but not opened in this process (dlopen would hand back an
    # already loaded library of the same path without reading the file again)
    so = native._compile(TINY, spec, d)
    so, manifest = native._paths(spec, d)
    assert native._verified(so, manifest, spec) == (True, "")
    marker = fresh / "constructor_ran"
    evil = fresh / "evil.c"
    evil.write_text(
        '#include <stdio.h>\n'
        f'__attribute__((constructor)) static void run(void) {{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n'
        "int tiny_answer(void) { return 666; }\n"
    )
    evil_so = fresh / "evil.so"
    subprocess.run([native.compiler()[0], "-shared", "-fPIC", "-o", str(evil_so), str(evil)], check=True)
    if attack == "planted":  # another library in its place, no manifest
        manifest.unlink()
        os.replace(evil_so, so)
    elif attack == "corrupt":  # flipped bytes, manifest unchanged
        data = bytearray(so.read_bytes())
        data[len(data) // 2] ^= 0xFF
        (fresh / "corrupt.so").write_bytes(bytes(data))
        os.chmod(fresh / "corrupt.so", 0o700)
        os.replace(fresh / "corrupt.so", so)
    elif attack == "manifest":  # a planted library with a manifest claiming it
        os.replace(evil_so, so)
        m = json.loads(manifest.read_text())
        m["so_sha256"] = "0" * 64
        manifest.write_text(json.dumps(m))
    elif attack == "symlink":  # a link to a library elsewhere
        so.unlink()
        so.symlink_to(evil_so)
    else:  # a library anyone may rewrite
        os.chmod(so, 0o666)
    native._forget()
    with pytest.warns(UserWarning, match="refused"):
        lib = native.library("tiny")
    assert lib is not None and not marker.exists() and lib.tiny_answer() == 42  # never opened
    assert not so.is_symlink() and native._verified(so, manifest, spec) == (True, "")  # rebuilt in its place


# ----------------------------------------------------------------------------- the switch, timeouts


def test_one_switch_turns_every_kernel_off(fresh, monkeypatch):
    from heli_torch.control._native import _lib as lqr_lib
    from heli_torch.dynamics.fast import native_available
    from heli_torch.inference import _align_kernels, _kalman_native

    monkeypatch.setenv("HELI_TORCH_NATIVE", "0")
    assert not native.enabled()
    assert _align_kernels.load() is None and _kalman_native._lib() is None and lqr_lib() is None
    assert not native_available()
    monkeypatch.setenv("HELI_TORCH_NATIVE", "auto")
    monkeypatch.setenv("HELI_TORCH_NO_KERNELS", "1")  # the alignment kernels' former switch: all off too
    assert not native.enabled() and _kalman_native._lib() is None
    monkeypatch.delenv("HELI_TORCH_NO_KERNELS")
    monkeypatch.setenv("HELI_TORCH_NATIVE", "kalman=torch")
    assert native.mode("kalman") == "off" and native.mode("align") == "auto"
    assert _kalman_native._lib() is None
    monkeypatch.setenv("HELI_TORCH_NATIVE", "kalman=fast")
    with pytest.raises(ValueError, match="HELI_TORCH_NATIVE"):
        native.mode()


def test_a_compile_that_hangs_times_out_and_torch_runs(fresh, monkeypatch):
    cc = fresh / "slowcc"
    cc.write_text("#!/bin/sh\nif [ \"$1\" = --version ]; then echo slowcc 1.0; exit 0; fi\nsleep 30\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("HELI_TORCH_NATIVE_TIMEOUT", "1")
    with pytest.warns(UserWarning, match="timed out"):
        assert native.library("kalman", "generic") is None
    assert native.library("kalman", "generic") is None  # not retried in this process
    assert native.choice("kalman", "generic")["use"] == "torch"


def test_a_failed_build_warns_once_and_torch_runs(fresh, monkeypatch):
    cc = fresh / "badcc"
    cc.write_text("#!/bin/sh\nif [ \"$1\" = --version ]; then echo badcc 1.0; exit 0; fi\necho 'no such thing' >&2; exit 1\n")
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    from heli_torch.inference.kalman import _information_smoother_torch, information_smoother
    from heli_torch.inference._kalman_native import probe_problem

    args = probe_problem(4, 3, 2)
    with pytest.warns(UserWarning, match="no such thing"):
        res = information_smoother(*args)
    ref = _information_smoother_torch(*args)
    assert all(torch.equal(a, b) for a, b in zip(res, ref))


# ----------------------------------------------------------------------------- the dispatcher


@needs_cc
def test_the_dispatcher_measures_once_caches_and_can_be_overridden(fresh, monkeypatch):
    calls = []

    def slow_native():
        calls.append(1)
        assert native.get("tiny") is not None  # while measured, the library is handed out
        return 2.0, 1.0  # native measured slower

    monkeypatch.setitem(native._probes, "tiny", slow_native)
    assert native.library("tiny") is not None
    assert native.get("tiny") is None and native.choice("tiny")["use"] == "torch"
    assert native.get("tiny") is None and len(calls) == 1  # measured once
    saved = json.loads((native.cache_dir() / "choices.json").read_text())
    assert [v["use"] for k, v in saved.items() if k.startswith("tiny:")] == ["torch"]
    native._forget()
    assert native.get("tiny") is None and len(calls) == 1  # once per machine: read back from the cache
    monkeypatch.setenv("HELI_TORCH_NATIVE", "tiny=on")  # overridden: native without measuring
    assert native.get("tiny") is not None
    monkeypatch.setenv("HELI_TORCH_NATIVE", "tiny=torch")
    assert native.get("tiny") is None
    monkeypatch.setitem(native._probes, "tiny", lambda: (1.0, 2.0))
    monkeypatch.delenv("HELI_TORCH_NATIVE")
    native._forget()
    (native.cache_dir() / "choices.json").unlink()
    assert native.get("tiny") is not None  # measured faster: native


@needs_cc
def test_native_is_picked_where_it_is_faster():
    """The real probes on this machine (the default cache: measured once per machine):
    each kernel is measured against its torch code and the faster one is picked (the
    kernels are several times faster here; a loaded machine could flip a close call,
    which is what the dispatcher is for)."""
    for name in ("kalman", "align"):
        c = native.choice(name)
        if "native_s" not in c:
            pytest.skip(f"{name}: {c['why']}")
        assert c["use"] in ("native", "torch") and c["native_s"] > 0 and c["torch_s"] > 0
        assert (c["use"] == "native") == (c["native_s"] <= c["torch_s"])


def test_every_kernels_probe_module_registers_its_probe():
    for name, kernel in native.KERNELS.items():
        if name == "tiny":
            continue
        assert kernel.probe_module, f"{name}: no probe_module"
        __import__(kernel.probe_module)
        assert name in native._probes, f"{kernel.probe_module} does not register a probe for {name!r}"


@needs_cc
def test_a_choice_asked_before_the_glue_is_imported_is_measured(tmp_path):
    """A fresh process that asks the dispatcher first, before any smoother call imported
    the smoother's glue (bench_smoother.py did): the choice is measured, not "native, no
    probe registered" kept for the process."""
    code = (
        "import sys\nfrom heli_torch import native\n"
        "assert 'heli_torch.inference._kalman_native' not in sys.modules\n"
        "c = native.choice('kalman')\nprint(c['why'])\nassert 'native_s' in c and 'torch_s' in c, c\n"
    )
    env = {**os.environ, "HELI_TORCH_CACHE": str(tmp_path / "cache")}
    for k in ("HELI_TORCH_NATIVE", "HELI_TORCH_NO_KERNELS", "HELI_TORCH_NATIVE_TARGET"):
        env.pop(k, None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("measured"), r.stdout


# ----------------------------------------------------------------------------- the targets


def _targets():
    import platform

    return ["x86-64-v2", "x86-64-v3", "native"] if platform.machine() == "x86_64" else ["native"]


def _cpu_has(flags: tuple[str, ...]) -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            line = next(ln for ln in f if ln.startswith("flags"))
    except (OSError, StopIteration):
        return False
    return all(f" {x}" in line for x in flags)


_RUNS = {"x86-64-v2": ("sse4_2", "popcnt"), "x86-64-v3": ("avx2", "fma", "bmi2"), "native": ()}


@needs_cc
@pytest.mark.parametrize("tgt", _targets())
def test_every_target_builds_and_agrees_with_torch(tgt):
    """The smoother and the alignment kernels (the ones whose code depends on the
    target's vector width) built for each target give the torch results."""
    if not _cpu_has(_RUNS[tgt]):
        pytest.skip(f"this CPU cannot run {tgt}")
    if not native.enabled():
        pytest.skip("native code off (HELI_TORCH_NATIVE=0)")
    from heli_torch.inference._kalman_native import probe_problem
    from heli_torch.inference.alignment import hard_align, soft_alignment_posterior
    from heli_torch.inference.kalman import _information_smoother_torch, information_smoother

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:  # the two builds at once (2 cores)
        lib, _ = pool.map(lambda k: native.library(k, tgt), ("kalman", "align"))
    assert lib is not None
    vb = lib.kalman_vector_bytes()
    want = {"x86-64-v2": 16, "x86-64-v3": 32}.get(tgt, 64 if _cpu_has(("avx512f",)) else 32 if _cpu_has(("avx",)) else 16)
    assert vb == want  # the SIMD width of the target, not a fixed 512 bits
    args = probe_problem(9, 37, 17, seed=3)
    ref = _information_smoother_torch(*args)
    with native.override(target=tgt, mode="on"):
        res = information_smoother(*args)
        for a, b in zip(res, ref):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
        g = torch.Generator().manual_seed(5)
        C = torch.rand(3, 20, 45, generator=g, dtype=torch.float64) * 10
        log_step = torch.log(torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64))
        lengths = torch.tensor([20, 17, 12])
        a = hard_align(C, log_step, lengths, backend="kernel")
        b = hard_align(C, log_step, lengths, backend="torch")
        assert torch.equal(a.tau, b.tau) and torch.allclose(a.cost, b.cost, rtol=1e-13, atol=0)
        p = soft_alignment_posterior(C, log_step, lengths, gamma=0.5, backend="kernel")
        q = soft_alignment_posterior(C, log_step, lengths, gamma=0.5, backend="torch")
        assert torch.allclose(p.value, q.value, rtol=1e-12, atol=0)
        assert torch.allclose(p.occupancy, q.occupancy, atol=1e-12)


def test_load_native_keeps_its_signature_over_the_one_build(fresh, monkeypatch):
    """``heli_torch.dynamics.fast.load_native`` (C source as a string) builds through
    the same cache and switch."""
    from heli_torch.dynamics.fast import load_native

    src = "void twice(int n, double *x) { for (int i = 0; i < n; i++) x[i] *= 2; }\n"
    sig = {"twice": [ctypes.c_int, ctypes.c_void_p]}
    if not HAS_CC:
        assert load_native("probe_twice", src, sig) is None
        return
    lib = load_native("probe_twice", src, sig)
    x = torch.arange(3, dtype=torch.float64)
    lib.twice(3, ctypes.c_void_p(x.data_ptr()))
    assert x.tolist() == [0.0, 2.0, 4.0]
    assert list(native.cache_dir().glob("src-probe_twice-*.json"))
    monkeypatch.setenv("HELI_TORCH_NATIVE", "0")
    native._forget()
    assert load_native("probe_twice", src, sig) is None


@needs_cc
def test_the_smoother_workspace_reuses_two_buffers_with_the_same_results():
    """``SmootherWorkspace`` (EM's E-step): successive calls write into two buffers in
    turn, each result valid until the second call after it, with the results of fresh
    outputs; the torch path ignores it."""
    if not native.enabled():
        pytest.skip("native code off (HELI_TORCH_NATIVE=0)")
    from heli_torch.inference._kalman_native import SmootherWorkspace, probe_problem
    from heli_torch.inference.kalman import information_smoother

    a1, a2 = probe_problem(9, 37, 17, seed=3), probe_problem(9, 37, 17, seed=4)
    ref1, ref2 = information_smoother(*a1), information_smoother(*a2)
    ws = SmootherWorkspace()
    r1 = information_smoother(*a1, workspace=ws)
    r2 = information_smoother(*a2, workspace=ws)
    for r, ref in ((r1, ref1), (r2, ref2)):  # both still valid after the second call
        for a, b in zip(r, ref):
            assert torch.equal(a, b)
    assert r1.cov.data_ptr() != r2.cov.data_ptr()
    r3 = information_smoother(*a2, workspace=ws)
    assert r3.cov.data_ptr() == r1.cov.data_ptr() and torch.equal(r3.cov, ref2.cov)  # the first buffer, reused
    r4 = information_smoother(*probe_problem(12, 37, 17, seed=5), workspace=ws)  # another size: new buffers
    assert r4.cov.shape == (12, 37, 37) and torch.equal(r3.cov, ref2.cov)


def test_native_threads_setting(monkeypatch):
    """The native kernels' threads: set_threads() over HELI_TORCH_NATIVE_THREADS over the
    CPUs this process may run on; the smoother takes 2 where two or more are allowed;
    a bad value is refused with the name of what was wrong, in the library and in the
    commands' ``native_threads``."""
    import os

    from heli_torch import native
    from heli_torch.inference._kalman_native import smoother_threads
    from heli_torch.workflows.common import CommandError, set_threads

    try:
        native.set_threads(None)
        monkeypatch.setenv("HELI_TORCH_NATIVE_THREADS", "1")
        assert native.threads() == 1 and smoother_threads() == 1
        monkeypatch.setenv("HELI_TORCH_NATIVE_THREADS", "3")
        assert native.threads() == 3 and smoother_threads() == 2
        native.set_threads(1)
        assert native.threads() == 1  # the explicit setting wins over the variable
        native.set_threads(None)
        monkeypatch.setenv("HELI_TORCH_NATIVE_THREADS", "two")
        with pytest.raises(ValueError, match="HELI_TORCH_NATIVE_THREADS"):
            native.threads()
        monkeypatch.delenv("HELI_TORCH_NATIVE_THREADS")
        assert native.threads() == len(os.sched_getaffinity(0))
        for bad in (0, -2, 1.5, True):
            with pytest.raises(ValueError, match="native threads"):
                native.set_threads(bad)
            with pytest.raises(CommandError, match="native_threads"):
                set_threads(None, bad)
        set_threads(None, 2)
        assert native.threads() == 2
    finally:
        native.set_threads(1)  # as tests/conftest.py sets it


def test_thread_chooser_follows_the_faster_count():
    """ThreadChooser against a scripted machine (seconds per step per count, changing over
    the calls): after the warm-up and two calls in use it probes the other count for two
    calls, keeps the faster, probes the loser at growing intervals (8, 16, 32, 32: the
    calls on the slower count stay a few per cent), moves within a few calls when the
    count in use slows past the other, and a single slow call does not set off a probe."""
    from heli_torch.inference._kalman_native import ThreadChooser

    with pytest.raises(ValueError, match="probe"):
        ThreadChooser(probe=4, window=3)
    ch = ThreadChooser(warmup=2, probe=2, every=8, max_every=32, window=3)
    key = "problem"
    speed = {1: 20.0, 2: 10.0}  # two threads twice as fast
    picks = []

    def call():
        k = ch.pick(key)
        picks.append(k)
        ch.record(key, k, speed[k])

    for _ in range(210):  # (the next scheduled probe is at call 236)
        call()
    assert picks[:6] == [2, 2, 2, 2, 1, 1]  # warm-up, two calls in use, the two-call probe
    starts = [i for i in range(len(picks)) if picks[i] == 1 and picks[i - 1] == 2]
    assert [b - a for a, b in zip(starts, starts[1:])] == [10, 18] + [34] * 5  # probe + 8, 16, 32, 32, ...
    assert picks.count(1) == 2 * len(starts)
    speed[2] = 30.0  # the second thread now costs more than it saves
    for _ in range(5):
        call()
    assert picks[-5:] == [2, 2, 2, 1, 1]  # its last 3 calls slower than one thread's probe: probed at once
    assert ch._state[key]["choice"] == 1
    n0 = len(picks)
    for _ in range(40):
        call()
    assert picks[n0:].count(2) == 4  # its probes only: 2 calls 8 on, 2 calls 16 after that
    speed[2] = 5.0
    for _ in range(40):
        call()
    assert picks[-5:] == [2] * 5  # back on two at its next probe
    st = ch.summary()[key]
    assert st["threads"] == 2 and st["calls"][1] + st["calls"][2] == len(picks)
    assert st["us_per_step"][2] == pytest.approx(5e6) and st["us_per_step"][1] == pytest.approx(20e6)
    speed[2] = 12.0  # one slow call on the count in use: no early probe (the fastest of its last 3 holds)
    call()
    state = ch._state[key]
    assert picks[-1] == 2 and state["probe_at"] > state["calls"] and not state["probing"]


def test_native_smoother_picks_threads_by_default(monkeypatch):
    """By default (no count set, two CPUs or more) the native smoother's calls go through
    the chooser, which times them and runs some on each count; the results are the same
    to the bit whichever it picks. A count that is set bypasses it."""
    kn = pytest.importorskip("heli_torch.inference._kalman_native")
    if kn._lib() is None:
        pytest.skip("native kalman library not available")
    from heli_torch import native

    args = kn.probe_problem(40, 9, 4, seed=2)
    monkeypatch.setattr(kn, "chooser", kn.ThreadChooser(warmup=1, every=2, max_every=2))
    monkeypatch.delenv("HELI_TORCH_NATIVE_THREADS", raising=False)
    monkeypatch.setattr(native, "threads", lambda: 2)
    try:
        native.set_threads(None)
        assert not native.threads_fixed()
        outs = [kn.native_information_smoother(*args) for _ in range(8)]
        (s,) = kn.chooser.summary().values()
        assert s["calls"][1] >= 2 and s["calls"][2] >= 2  # probes and picks on both counts
        for r in outs[1:]:
            for x, z in zip(r, outs[0]):
                assert torch.equal(x, z)
        ws = kn.SmootherWorkspace()  # its two buffers' first calls time the page faults: not recorded
        for expect in (False, False, True):
            kn.native_information_smoother(*args, workspace=ws)
            (s2,) = kn.chooser.summary().values()
            assert (sum(s2["calls"].values()) == sum(s["calls"].values()) + 1) == expect
        native.set_threads(2)
        assert native.threads_fixed() and kn.smoother_threads(("any",)) == 2
        kn.native_information_smoother(*args)
        (s,) = kn.chooser.summary().values()
        assert sum(s["calls"].values()) == 9  # that call was not recorded
    finally:
        native.set_threads(1)  # as tests/conftest.py sets it
