"""CPU kernels outside XLA's loop emitter, built on first use and called as XLA FFI targets.

`composite.cc` composites binned Gaussians (forward and backward) with the semantics of
`jaxrig.tiles.composite`; `binning.cc` builds the work units of
`jaxrig.tiles.bin_gaussians`. Their pure-JAX versions stay the reference and the path
on other backends. On XLA:CPU the compositing loops are dominated by per-iteration
dispatch (a few small thunks per depth slot per unit batch), and the binning sorts
its whole pair capacity; the kernels walk every tile's list in plain, vectorised C++
loops and bin by one counting sort.

Build: the sources are compiled into one library once per machine with the system's
C++ compiler (``$CXX`` or ``g++``; C++20) against the XLA FFI headers that jaxlib ships,
into ``$JAXRIG_NATIVE_CACHE`` (default ``~/.cache/jaxrig/native``) under a name that
hashes the sources, the compiler, the jaxlib version and the CPU's feature flags (the build
uses ``-march=native``). Without a compiler, or when the build fails, `available()`
is False with the reason in `unavailable_reason()`, and rendering uses the pure-JAX
code (same results to float rounding). ``JAXRIG_NATIVE=0`` turns the kernels off;
``JAXRIG_NATIVE_THREADS`` caps the compositor's worker threads (default: every core).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

__all__ = ["available", "unavailable_reason", "library_path", "FORWARD", "BACKWARD", "BIN"]

FORWARD = "jaxrig_composite_forward"
BACKWARD = "jaxrig_composite_backward"
BIN = "jaxrig_bin_gaussians"
_SOURCES = [Path(__file__).with_name(f) for f in ("composite.cc", "binning.cc")]
_FLAGS = ["-O3", "-march=native", "-fno-math-errno", "-std=c++20",
          "-shared", "-fPIC", "-pthread"]

_lock = threading.Lock()
_state: dict = {}


def _cpu_tag() -> str:
    """The CPU's feature flags (what ``-march=native`` compiles for)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cache_dir() -> Path:
    env = os.environ.get("JAXRIG_NATIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "jaxrig" / "native"


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "g++"))


def library_path() -> Path | None:
    """Where this machine's build of the kernels lives (None without a compiler)."""
    import jaxlib

    cxx = _compiler()
    if cxx is None:
        return None
    key = hashlib.sha256()
    for part in (*(src.read_bytes() for src in _SOURCES), cxx.encode(), " ".join(_FLAGS).encode(),
                 jaxlib.__version__.encode(), _cpu_tag().encode(), platform.machine().encode()):
        key.update(part)
        key.update(b"\0")
    return _cache_dir() / f"kernels-{key.hexdigest()[:20]}.so"


def _build(out: Path) -> None:
    import jax

    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [_compiler(), *_FLAGS, f"-I{jax.ffi.include_dir()}", *map(str, _SOURCES)]
    # Build beside the target and rename: concurrent builders (test workers) never
    # load a half-written library.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        res = subprocess.run([*cmd, "-o", tmp], capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> None:
    import jax

    if os.environ.get("JAXRIG_NATIVE", "1") == "0":
        raise RuntimeError("JAXRIG_NATIVE=0")
    path = library_path()
    if path is None:
        raise RuntimeError(f"no C++ compiler ({os.environ.get('CXX', 'g++')}) on PATH")
    if not path.exists():
        _build(path)
    lib = ctypes.cdll.LoadLibrary(str(path))
    jax.ffi.register_ffi_target(FORWARD, jax.ffi.pycapsule(lib.JaxrigCompositeForward),
                                platform="cpu")
    jax.ffi.register_ffi_target(BACKWARD, jax.ffi.pycapsule(lib.JaxrigCompositeBackward),
                                platform="cpu")
    jax.ffi.register_ffi_target(BIN, jax.ffi.pycapsule(lib.JaxrigBinGaussians), platform="cpu")
    _state["path"] = path


def available() -> bool:
    """Whether the CPU kernels are built and registered (builds them on the first call)."""
    with _lock:
        if "ok" not in _state:
            try:
                _load()
                _state["ok"] = True
            except Exception as e:  # any failure means: use the pure-JAX code
                _state["ok"] = False
                _state["reason"] = f"{type(e).__name__}: {e}"
                if os.environ.get("JAXRIG_NATIVE", "1") != "0":
                    warnings.warn(
                        "jaxrig: the native CPU kernels are unavailable, rendering uses "
                        f"the slower pure-JAX code ({_state['reason'][:300]})",
                        RuntimeWarning, stacklevel=2)
        return _state["ok"]


def unavailable_reason() -> str | None:
    """Why `available()` is False (None when it is True or was not asked yet)."""
    return _state.get("reason")
