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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fjm_codegen.codegen.emit import EmittedController, template_environment

#: Flags every generated controller must compile clean under.
STRICT_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror")

_counter = itertools.count()


class CompileError(RuntimeError):
    """The C compiler rejected a generated controller; the message has its output."""


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` if set, else ``cc``."""
    return shlex.split(os.environ.get("CC", "cc"))


def controller_meta(header: str) -> tuple[str, int, int, str]:
    """``(name, n_links, n_state, real)`` read from a generated controller header.

    ``name`` is the name the controller's files and symbols are built from
    (``fjm_<name>.c``, ``fjm_<name>_control``): the task for a double build,
    ``<task>_f`` for a float build. :func:`controller_info` has the task itself
    and more.
    """
    info = controller_info(header)
    return info.stem, info.n_links, info.n_state, info.real


@dataclass(frozen=True)
class ControllerInfo:
    """What a generated controller header declares.

    ``stem`` names the files and symbols (``fjm_<stem>.h``, ``fjm_<stem>_control``,
    macros ``FJM_<STEM>_*``); ``task`` is the config's task. ``has_raw`` says
    whether ``fjm_<stem>_control_raw`` (torques before the clip) is declared;
    ``torque_limits`` are the per-joint limits (empty for a header older than
    the per-joint macros).
    """

    task: str
    stem: str
    n_links: int
    real: str
    has_raw: bool
    torque_limits: tuple[float, ...]
    min_rate: float | None
    #: lengths of the run-time reference r[] and parameters p[] (0: the controller does not take them)
    n_r: int = 0
    n_p: int = 0

    @property
    def n_state(self) -> int:
        return 4 * self.n_links

    @property
    def prefix(self) -> str:
        """``fjm_<stem>``: the prefix of the controller's functions."""
        return f"fjm_{self.stem}"

    @property
    def header_name(self) -> str:
        return f"fjm_{self.stem}.h"

    @property
    def source_name(self) -> str:
        return f"fjm_{self.stem}.c"


def _c_number(text: str) -> float:
    return float(text.rstrip("fF"))


def controller_info(header: str) -> ControllerInfo:
    """Read a :class:`ControllerInfo` from a generated controller header (``ValueError`` if it is not one)."""
    name = re.search(r"^int fjm_(\w+)_control\((\w+) t,", header, re.M)
    if not name:
        raise ValueError("not a fjm-codegen controller header")
    stem, real = name.group(1), name.group(2)
    n = re.search(rf"^#define FJM_{stem.upper()}_N_LINKS (\d+)$", header, re.M)
    if not n or real not in ("double", "float"):
        raise ValueError("not a fjm-codegen controller header")
    n_links = int(n.group(1))
    task = re.search(r'controller "(\w+)"', header)
    task = task.group(1) if task else stem
    limits = []
    for i in range(n_links):
        m = re.search(rf"^#define FJM_{stem.upper()}_TORQUE_LIMIT_{i} (\S+)$", header, re.M)
        if not m:
            limits = []
            break
        limits.append(_c_number(m.group(1)))
    rate = re.search(rf"^#define FJM_{stem.upper()}_MIN_RATE_HZ (\S+)$", header, re.M)
    has_raw = re.search(rf"^int fjm_{stem}_control_raw\(", header, re.M) is not None
    sizes = {}
    for key in ("N_R", "N_P"):
        m = re.search(rf"^#define FJM_{stem.upper()}_{key} (\d+)$", header, re.M)
        sizes[key] = int(m.group(1)) if m else 0
    return ControllerInfo(task=task, stem=stem, n_links=n_links, real=real, has_raw=has_raw,
                          torque_limits=tuple(limits), min_rate=_c_number(rate.group(1)) if rate else None,
                          n_r=sizes["N_R"], n_p=sizes["N_P"])


def find_headers(directory: str | Path) -> list[Path]:
    """The controller headers in ``directory`` (``fjm_*.h``), sorted."""
    return sorted(Path(directory).glob("fjm_*.h"))


class CompiledController:
    """A generated controller compiled into a private shared library.

    Parameters
    ----------
    directory : path
        Directory holding ``fjm_<stem>.h`` and ``fjm_<stem>.c`` (``<stem>`` is the
        task, plus ``_f`` for a float build).
    cflags : sequence of str, optional
        Extra compiler flags (optimisation, sanitizers, ...).
    stem : str, optional
        Which build to compile when ``directory`` holds more than one (for
        instance a double and a float build of the same task).
    """

    def __init__(self, directory: str | Path, cflags: tuple[str, ...] = ("-O2",), stem: str | None = None):
        directory = Path(directory)
        if stem is not None:
            headers = [directory / f"fjm_{stem}.h"]
            if not headers[0].is_file():
                raise FileNotFoundError(f"no fjm_{stem}.h in {directory}")
        else:
            headers = find_headers(directory)
            if len(headers) != 1:
                raise FileNotFoundError(f"expected one fjm_*.h in {directory}")
        self.info = controller_info(headers[0].read_text())
        if stem is not None and self.info.stem != stem:
            raise ValueError(f"{headers[0]}: declares fjm_{self.info.stem}_control, not fjm_{stem}_control")
        self.name, self.n, self.nx, self.real = self.info.stem, self.info.n_links, self.info.n_state, self.info.real
        self.task = self.info.task
        self._tmp = tempfile.TemporaryDirectory(prefix="fjm-build-")
        build = Path(self._tmp.name)
        batch = build / f"fjm_{self.name}_batch.c"
        self.n_r, self.n_p = self.info.n_r, self.info.n_p
        batch.write_text(template_environment().get_template("harness_batch.c.j2").render(
            name=self.name, real=self.real, n=self.n, nx=self.nx, raw=self.info.has_raw, n_r=self.n_r,
            n_p=self.n_p))
        self.library = build / f"libfjm_{self.name}_{os.getpid()}_{next(_counter)}.so"
        cmd = [*compiler(), *STRICT_CFLAGS, *cflags, "-fPIC", "-shared", f"-I{directory}",
               str(directory / self.info.source_name), str(batch), "-o", str(self.library), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise CompileError(f"{' '.join(cmd)}\n{proc.stderr}")
        self.warnings = proc.stderr
        self._lib = ctypes.CDLL(str(self.library))
        self._ctype = ctypes.c_float if self.real == "float" else ctypes.c_double
        self._dtype = np.float32 if self.real == "float" else np.float64
        ptr = ctypes.POINTER(self._ctype)
        extra = [ptr] * ((self.n_r > 0) + (self.n_p > 0))  # r[] and/or p[]
        self._control = getattr(self._lib, f"fjm_{self.name}_control")
        self._control.argtypes = [self._ctype, ptr, *extra, ptr]
        self._control.restype = ctypes.c_int
        self._batch = getattr(self._lib, f"fjm_{self.name}_batch")
        self._batch.argtypes = [ctypes.c_long, ptr, ptr, *extra, ptr, ctypes.POINTER(ctypes.c_int)]
        self._batch.restype = ctypes.c_int
        self._control_raw = self._batch_raw = None
        if self.info.has_raw:
            self._control_raw = getattr(self._lib, f"fjm_{self.name}_control_raw")
            self._control_raw.argtypes = [self._ctype, ptr, *extra, ptr, ptr]
            self._control_raw.restype = ctypes.c_int
            self._batch_raw = getattr(self._lib, f"fjm_{self.name}_batch_raw")
            self._batch_raw.argtypes = [ctypes.c_long, ptr, ptr, *extra, ptr, ptr, ctypes.POINTER(ctypes.c_int)]
            self._batch_raw.restype = ctypes.c_int
        self.function_pointer = ctypes.cast(self._control, ctypes.c_void_p).value

    @property
    def has_raw(self) -> bool:
        """Whether the controller has ``fjm_<stem>_control_raw``."""
        return self._control_raw is not None

    def _state(self, x) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=self._dtype)
        if x.shape != (self.nx,):
            raise ValueError(f"x must have {self.nx} entries")
        return x

    def _runtime(self, r, p, rows: int | None) -> list[np.ndarray]:
        """``[r, p]`` as the controller takes them (only those it has), checked for size.

        ``rows`` None: one evaluation (vectors); else ``rows`` evaluations
        (``(rows, n)`` arrays, or one vector broadcast to every row).
        """
        out = []
        for name, value, size in (("r", r, self.n_r), ("p", p, self.n_p)):
            if size == 0:
                if value is not None and np.size(value):
                    raise ValueError(f"fjm_{self.name} takes no {name}[]")
                continue
            if value is None:
                raise ValueError(f"fjm_{self.name} takes {name}[{size}]: give {name}=")
            arr = np.asarray(value, dtype=self._dtype)
            shape = (size,) if rows is None else (rows, size)
            if arr.shape != shape:
                if rows is None or arr.shape != (size,):
                    raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
                arr = np.broadcast_to(arr, shape)
            out.append(np.ascontiguousarray(arr))
        return out

    def __call__(self, t: float, x, r=None, p=None) -> tuple[int, np.ndarray]:
        """Evaluate once: ``(status, u)``; ``r`` and ``p`` when the controller takes them."""
        x = self._state(x)
        u = np.zeros(self.n, dtype=self._dtype)
        ptr = ctypes.POINTER(self._ctype)
        extra = [a.ctypes.data_as(ptr) for a in self._runtime(r, p, None)]
        status = self._control(t, x.ctypes.data_as(ptr), *extra, u.ctypes.data_as(ptr))
        return status, u.astype(float)

    def raw(self, t: float, x, r=None, p=None) -> tuple[int, np.ndarray, np.ndarray]:
        """Evaluate once with ``fjm_<stem>_control_raw``: ``(status, u, u_raw)``."""
        if not self.has_raw:
            raise ValueError(f"fjm_{self.name} has no fjm_{self.name}_control_raw (regenerate it)")
        x = self._state(x)
        u = np.zeros(self.n, dtype=self._dtype)
        u_raw = np.zeros(self.n, dtype=self._dtype)
        ptr = ctypes.POINTER(self._ctype)
        extra = [a.ctypes.data_as(ptr) for a in self._runtime(r, p, None)]
        status = self._control_raw(t, x.ctypes.data_as(ptr), *extra, u.ctypes.data_as(ptr), u_raw.ctypes.data_as(ptr))
        return status, u.astype(float), u_raw.astype(float)

    def _batch_args(self, t, x, r=None, p=None):
        x = np.ascontiguousarray(np.atleast_2d(x), dtype=self._dtype)
        t = np.ascontiguousarray(np.broadcast_to(t, (x.shape[0],)), dtype=self._dtype)
        if x.shape[1] != self.nx:
            raise ValueError(f"x must have {self.nx} columns")
        return t, x, self._runtime(r, p, x.shape[0])

    def batch(self, t, x, r=None, p=None) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate at many states in one call: ``t`` (N,), ``x`` (N, nx) [, ``r`` (N, n_r), ``p`` (N, n_p)] -> ``(status, u)``."""
        t, x, extra = self._batch_args(t, x, r, p)
        u = np.zeros((x.shape[0], self.n), dtype=self._dtype)
        status = np.zeros(x.shape[0], dtype=np.intc)
        ptr = ctypes.POINTER(self._ctype)
        self._batch(x.shape[0], t.ctypes.data_as(ptr), x.ctypes.data_as(ptr), *[a.ctypes.data_as(ptr) for a in extra],
                    u.ctypes.data_as(ptr), status.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        return status, u.astype(float)

    def batch_raw(self, t, x, r=None, p=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`batch` through ``fjm_<stem>_control_raw``: ``(status, u, u_raw)``."""
        if not self.has_raw:
            raise ValueError(f"fjm_{self.name} has no fjm_{self.name}_control_raw (regenerate it)")
        t, x, extra = self._batch_args(t, x, r, p)
        u = np.zeros((x.shape[0], self.n), dtype=self._dtype)
        u_raw = np.zeros((x.shape[0], self.n), dtype=self._dtype)
        status = np.zeros(x.shape[0], dtype=np.intc)
        ptr = ctypes.POINTER(self._ctype)
        self._batch_raw(x.shape[0], t.ctypes.data_as(ptr), x.ctypes.data_as(ptr),
                        *[a.ctypes.data_as(ptr) for a in extra], u.ctypes.data_as(ptr),
                        u_raw.ctypes.data_as(ptr), status.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        return status, u.astype(float), u_raw.astype(float)


def compile_emitted(emitted: EmittedController, cflags: tuple[str, ...] = ("-O2",)) -> CompiledController:
    """Compile an in-memory controller (written to a private temporary directory)."""
    tmp = tempfile.mkdtemp(prefix="fjm-src-")
    try:
        for rel, text in emitted.files.items():
            path = Path(tmp) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
        return CompiledController(Path(tmp) / emitted.task, cflags, stem=emitted.stem)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
