"""The loop engine's build cache: a second engine of the same controller links the stored objects.

A run through stored objects must be bit for bit the run of a fresh build; a stored object that
is damaged is rebuilt; other C text gets other objects; ``FJM_CODEGEN_CACHE=off`` writes nothing.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from fjm_codegen.codegen import build_cache
from fjm_codegen.codegen.emit import emit_controller
from fjm_codegen.config import schema
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive
from fjm_codegen.sim import loop


@pytest.fixture(scope="module")
def ellipse():
    cfg = schema.load(None)
    model, task = derive(cfg.arm), cfg.task("ellipse")
    return cfg, model, task, loop.task_error_function(model, task)


def _emitted(ellipse, k: float):
    from dataclasses import replace

    cfg, model, task, _ = ellipse
    task = replace(task, slow=replace(task.slow, k=k))
    return emit_controller(build_law(model, task, cfg.pinv), "double", cfg.source)


def _run(ellipse, emitted, compiled: list):
    cfg, _, _, err = ellipse
    eng = loop.Engine(cfg.arm, err, source=emitted, task="ellipse")
    compiled.append(eng)
    return eng.run(np.zeros(eng.ny), horizon=0.2, loop=cfg.loop("mcu"))


def _objects(root):
    return sorted((root / "objects").glob("*.o"))


@pytest.fixture
def counted(monkeypatch):
    """The units each engine build compiles (the compiler still runs: this only records its jobs)."""
    calls = []
    real = loop._compile_units

    def record(cc, include_dir, units):
        calls.append([source.name for _, source, _ in units])
        return real(cc, include_dir, units)

    monkeypatch.setattr(loop, "_compile_units", record)
    return calls


def test_second_engine_links_stored_objects_and_runs_the_same(ellipse, tmp_path, monkeypatch, counted):
    monkeypatch.setenv("FJM_CODEGEN_CACHE", str(tmp_path))
    emitted, engines = _emitted(ellipse, 5.0), []
    first = _run(ellipse, emitted, engines)
    assert counted == [["fjm_loop.c", "fjm_ellipse.c"]]
    assert len(_objects(tmp_path)) == 2
    second = _run(ellipse, emitted, engines)
    assert counted[1] == []  # nothing compiled: both units came from the store
    monkeypatch.setenv("FJM_CODEGEN_CACHE", "off")
    fresh = _run(ellipse, emitted, engines)
    assert counted[2] == ["fjm_loop.c", "fjm_ellipse.c"]
    assert np.max(np.abs(first["u"])) > 1.0
    for key in ("y", "u", "status", "y_final"):
        assert np.array_equal(first[key], second[key]), key
        assert np.array_equal(first[key], fresh[key]), key


def test_other_gains_get_other_objects(ellipse, tmp_path, monkeypatch, counted):
    monkeypatch.setenv("FJM_CODEGEN_CACHE", str(tmp_path))
    engines = []
    a = _run(ellipse, _emitted(ellipse, 5.0), engines)
    b = _run(ellipse, _emitted(ellipse, 8.0), engines)
    # the controller's text differs (its gain literal), and the engine includes its header: both rebuilt
    assert counted == [["fjm_loop.c", "fjm_ellipse.c"], ["fjm_loop.c", "fjm_ellipse.c"]]
    assert len(_objects(tmp_path)) == 4
    assert not np.array_equal(a["u"], b["u"])


def test_damaged_stored_object_is_rebuilt(ellipse, tmp_path, monkeypatch, counted):
    monkeypatch.setenv("FJM_CODEGEN_CACHE", str(tmp_path))
    emitted, engines = _emitted(ellipse, 5.0), []
    first = _run(ellipse, emitted, engines)
    for obj in _objects(tmp_path):
        obj.write_bytes(b"not an object file")
    again = _run(ellipse, emitted, engines)
    assert counted[-1] == ["fjm_loop.c", "fjm_ellipse.c"]  # the link failed, everything built afresh
    assert np.array_equal(first["u"], again["u"])
    assert all(obj.read_bytes()[:4] == b"\x7fELF" for obj in _objects(tmp_path))  # stored again, whole


def test_off_writes_nothing(ellipse, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("FJM_CODEGEN_CACHE", "off")
    assert build_cache.cache_dir() is None
    _run(ellipse, _emitted(ellipse, 5.0), [])
    assert list(tmp_path.iterdir()) == []
    monkeypatch.delenv("FJM_CODEGEN_CACHE")
    assert build_cache.cache_dir() == tmp_path / "fjm-codegen"
    monkeypatch.setenv("FJM_CODEGEN_CACHE", "")  # empty: the default, not the working directory
    assert build_cache.cache_dir() == tmp_path / "fjm-codegen"


def test_store_keeps_the_most_recent(tmp_path, monkeypatch):
    monkeypatch.setenv("FJM_CODEGEN_CACHE", str(tmp_path))
    monkeypatch.setattr(build_cache, "MAX_ENTRIES", 3)
    built = tmp_path / "unit.o"
    for i in range(5):
        built.write_bytes(bytes([i]) * 8)
        build_cache.store(f"key{i}", built)
        os.utime(tmp_path / "objects" / f"key{i}.o", (1000.0 + i, 1000.0 + i))  # distinct ages
    kept = {p.stem for p in _objects(tmp_path)}
    assert len(kept) == 3 and "key4" in kept
    target = tmp_path / "out.o"
    assert build_cache.lookup("key4", target) and target.read_bytes() == bytes([4]) * 8
    assert not build_cache.lookup("missing", target)
