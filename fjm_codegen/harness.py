"""Compile generated controllers with the system C compiler and load them with ctypes.

Each build goes to its own directory and file name, because ``dlopen`` caches
libraries by path: reusing a path would silently return the old code.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import re
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from .emit import EmittedController, template_environment

#: Flags every generated controller must compile clean under.
STRICT_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror")

_counter = itertools.count()


class CompileError(RuntimeError):
    """The C compiler rejected a generated controller; the message has its output."""


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` if set, else ``cc``."""
    return shlex.split(os.environ.get("CC", "cc"))


def controller_meta(header: str) -> tuple[str, int, int, str]:
    """``(task, n_links, n_state, real)`` read from a generated controller header."""
    name = re.search(r"int fjm_(\w+)_control\((\w+) t", header)
    n = re.search(r"#define FJM_\w+_N_LINKS (\d+)", header)
    if not name or not n:
        raise ValueError("not a fjm-codegen controller header")
    n_links = int(n.group(1))
    return name.group(1), n_links, 4 * n_links, name.group(2)


class CompiledController:
    """A generated controller compiled into a private shared library.

    Parameters
    ----------
    directory : path
        Directory holding ``fjm_<task>.h`` and ``fjm_<task>.c``.
    cflags : sequence of str, optional
        Extra compiler flags (optimisation, sanitizers, ...).
    """

    def __init__(self, directory: str | Path, cflags: tuple[str, ...] = ("-O2",)):
        directory = Path(directory)
        headers = sorted(directory.glob("fjm_*.h"))
        if len(headers) != 1:
            raise FileNotFoundError(f"expected one fjm_*.h in {directory}")
        self.name, self.n, self.nx, self.real = controller_meta(headers[0].read_text())
        self._tmp = tempfile.TemporaryDirectory(prefix="fjm-build-")
        build = Path(self._tmp.name)
        batch = build / f"fjm_{self.name}_batch.c"
        batch.write_text(template_environment().get_template("harness_batch.c.j2").render(
            name=self.name, real=self.real, n=self.n, nx=self.nx))
        self.library = build / f"libfjm_{self.name}_{os.getpid()}_{next(_counter)}.so"
        cmd = [*compiler(), *STRICT_CFLAGS, *cflags, "-fPIC", "-shared", f"-I{directory}",
               str(directory / f"fjm_{self.name}.c"), str(batch), "-o", str(self.library), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise CompileError(f"{' '.join(cmd)}\n{proc.stderr}")
        self.warnings = proc.stderr
        self._lib = ctypes.CDLL(str(self.library))
        self._ctype = ctypes.c_float if self.real == "float" else ctypes.c_double
        self._dtype = np.float32 if self.real == "float" else np.float64
        ptr = ctypes.POINTER(self._ctype)
        self._control = getattr(self._lib, f"fjm_{self.name}_control")
        self._control.argtypes = [self._ctype, ptr, ptr]
        self._control.restype = ctypes.c_int
        self._batch = getattr(self._lib, f"fjm_{self.name}_batch")
        self._batch.argtypes = [ctypes.c_long, ptr, ptr, ptr, ctypes.POINTER(ctypes.c_int)]
        self._batch.restype = ctypes.c_int
        self.function_pointer = ctypes.cast(self._control, ctypes.c_void_p).value

    def __call__(self, t: float, x) -> tuple[int, np.ndarray]:
        """Evaluate once: ``(status, u)``."""
        x = np.ascontiguousarray(x, dtype=self._dtype)
        if x.shape != (self.nx,):
            raise ValueError(f"x must have {self.nx} entries")
        u = np.zeros(self.n, dtype=self._dtype)
        ptr = ctypes.POINTER(self._ctype)
        status = self._control(t, x.ctypes.data_as(ptr), u.ctypes.data_as(ptr))
        return status, u.astype(float)

    def batch(self, t, x) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate at many states in one call: ``t`` (N,), ``x`` (N, nx) -> ``(status, u)``."""
        x = np.ascontiguousarray(np.atleast_2d(x), dtype=self._dtype)
        t = np.ascontiguousarray(np.broadcast_to(t, (x.shape[0],)), dtype=self._dtype)
        if x.shape[1] != self.nx:
            raise ValueError(f"x must have {self.nx} columns")
        u = np.zeros((x.shape[0], self.n), dtype=self._dtype)
        status = np.zeros(x.shape[0], dtype=np.intc)
        ptr = ctypes.POINTER(self._ctype)
        self._batch(x.shape[0], t.ctypes.data_as(ptr), x.ctypes.data_as(ptr), u.ctypes.data_as(ptr),
                    status.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        return status, u.astype(float)


def compile_emitted(emitted: EmittedController, cflags: tuple[str, ...] = ("-O2",)) -> CompiledController:
    """Compile an in-memory controller (written to a private temporary directory)."""
    tmp = tempfile.mkdtemp(prefix="fjm-src-")
    try:
        for rel, text in emitted.files.items():
            path = Path(tmp) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
        return CompiledController(Path(tmp) / emitted.task, cflags)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
