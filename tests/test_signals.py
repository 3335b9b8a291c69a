"""fjm_codegen.sim.signals: reference inputs from CSV files, against the functions they sample."""
import math

import numpy as np
import pytest

from fjm_codegen.sim import signals
from fjm_codegen.sim.signals import ReferenceError, from_function, load_reference, table


def ellipse(t):
    return [0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t), -0.6 * np.cos(t), 0.6 * np.sin(t), 0.6 * np.cos(t)]


def write(path, header, rows):
    path.write_text(header + "\n" + "\n".join(",".join(f"{v!r}" if isinstance(v, float) else str(v) for v in row)
                                              for row in rows) + "\n")
    return path


def samples(t, columns):
    """Rows of the ellipse at times t: columns from t, px, px_dot, px_ddot, py, py_dot, py_ddot."""
    index = dict(px=0, px_dot=1, px_ddot=2, py=3, py_dot=4, py_ddot=5)
    return [[float(tk)] + [float(ellipse(tk)[index[c]]) for c in columns] for tk in t]


def test_all_columns_interpolate_to_the_function(tmp_path):
    """Values and both derivatives at 1 kHz: cubic Hermite splines, exact to 1e-9 between rows."""
    cols = ["px", "px_dot", "px_ddot", "py", "py_dot", "py_ddot"]
    t = np.arange(0.0, 2.0005, 1e-3)
    sig = load_reference(write(tmp_path / "e.csv", "t," + ",".join(cols), samples(t, cols)), ("px", "py"))
    probe = np.linspace(0.0, 2.0, 777)
    assert np.max(np.abs(sig(probe) - np.array([ellipse(tk) for tk in probe]))) < 1e-9
    assert sig.source == {"px": ("file",) * 3, "py": ("file",) * 3}
    assert sig.covers(0.0, 2.0) and not sig.covers(0.0, 2.1)


def test_values_only_by_smoothing_spline(tmp_path):
    """Values only: a smoothing spline (lam = 0 interpolates); inside, away from the ends, the derivatives
    follow the function (1e-4 on the acceleration at 10 ms spacing, 0.2 s from the ends)."""
    t = np.arange(0.0, 3.0005, 1e-2)
    sig = load_reference(write(tmp_path / "v.csv", "t,px,py", samples(t, ["px", "py"])), ("px", "py"),
                         smoothing=0.0)
    probe = np.linspace(0.2, 2.8, 101)
    got, want = sig(probe), np.array([ellipse(tk) for tk in probe])
    assert np.max(np.abs(got[:, [0, 3]] - want[:, [0, 3]])) < 1e-7
    assert np.max(np.abs(got - want)) < 1e-4
    assert sig.source["px"] == ("file", "spline", "spline")


def test_outside_the_file_the_reference_stands_still(tmp_path):
    t = np.arange(0.0, 1.0005, 1e-2)
    cols = ["px", "px_dot", "py", "py_dot"]
    sig = load_reference(write(tmp_path / "e.csv", "t," + ",".join(cols), samples(t, cols)), ("px", "py"))
    after = sig(5.0)
    assert after[[1, 2, 4, 5]].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert after[0] == pytest.approx(0.3 * math.sin(1.0), abs=1e-12)
    assert sig(-1.0)[3] == pytest.approx(-0.6, abs=1e-12)


def test_table_samples_the_grid():
    sig = from_function(("px", "py"), ellipse)
    rows = table(sig, 0.5, 1e-3, 4)
    assert rows.shape == (4, 6) and rows.flags["C_CONTIGUOUS"]
    assert np.array_equal(rows[2], np.array(ellipse(0.5 + 2e-3)))
    with pytest.raises(ValueError, match="dt"):
        table(sig, 0.0, 0.0, 3)


@pytest.mark.parametrize("header, edit, column", [
    ("t,px", None, "'py'"),
    ("time,px,py", None, "'t'"),
    ("t,px,py", lambda rows: rows[:3] + [rows[2]] + rows[4:], "'t'"),
    ("t,px,py", lambda rows: rows[:1] + [[rows[1][0], float("nan"), rows[1][2]]] + rows[2:], "'px'"),
    ("t,px,py", lambda rows: rows[:1] + [[rows[1][0], rows[1][1], "abc"]] + rows[2:], "'py'"),
    ("t,px,py,py_ddot", None, "'py_dot'"),
])
def test_bad_files_name_the_column(tmp_path, header, edit, column):
    n = len(header.split(","))
    rows = [[round(0.01 * k, 6)] + [0.1 * k] * (n - 1) for k in range(8)]
    if edit:
        rows = edit(rows)
    path = write(tmp_path / "bad.csv", header, rows)
    with pytest.raises(ReferenceError) as info:
        load_reference(path, ("px", "py"))
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)) and column in message
    assert info.value.column == column.strip("'")


def test_too_few_rows_and_missing_file(tmp_path):
    with pytest.raises(ReferenceError, match="at least 5"):
        load_reference(write(tmp_path / "s.csv", "t,px", [[0.0, 0.0], [0.1, 0.1]]), ("px",))
    with pytest.raises(ReferenceError, match="no such file"):
        load_reference(tmp_path / "none.csv", ("px",))
    assert signals.MIN_ROWS == 5


# ------------------------------------------------------------ one row convention for every CSV reader


def _line_of(text: str, marker: str) -> int:
    """The 1-based line of ``text`` that holds ``marker``, as an editor numbers it (independent of the readers)."""
    hits = [k + 1 for k, line in enumerate(text.split("\n")) if marker in line]
    assert len(hits) == 1
    return hits[0]


def _cli(*args):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *map(str, args)], capture_output=True, text=True,
                          cwd=root)


def test_reference_and_log_readers_name_the_same_line(tmp_path):
    """``simulate --reference`` and ``identify --log`` name a bad cell by its line in the file (header = line 1).

    The reference file has comment and blank lines before and among the data, so its line numbers, data-row
    numbers and data indices all differ; the identification log has none, so there a data-row count would be
    off by one.
    """
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    t = np.arange(0.0, 0.05 + 5e-4, 1e-3)
    rows = [",".join(repr(float(v)) for v in [tk, *ellipse(tk)]) for tk in t]
    rows[20] = rows[20].replace(rows[20].split(",")[1], "nan", 1)  # px at data index 20
    text = "# a comment\n\nt,px,px_dot,px_ddot,py,py_dot,py_ddot\n" + "\n".join(rows[:10]) + "\n# gap\n" \
        + "\n".join(rows[10:]) + "\n"
    ref = tmp_path / "ref.csv"
    ref.write_text(text)
    proc = _cli("simulate", "--config", root / "examples" / "runtime.toml", "--task", "track", "--rate", 1000,
                "--horizon", 0.02, "--reference", ref)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f"at line {_line_of(text, 'nan')} (nan)" in proc.stderr, proc.stderr

    n, samples = 2, 400
    tt = np.arange(samples) * 1e-3
    data = np.column_stack([tt] + [0.01 * np.sin((k + 1) * tt) for k in range(3 * n)])
    lines = [",".join(repr(float(v)) for v in row) for row in data]
    lines[250] = lines[250].split(",", 1)[0] + ",nan," + lines[250].split(",", 2)[2]  # q_link_1, data index 250
    log_text = "t,q_link_1,q_link_2,q_motor_1,q_motor_2,u_1,u_2\n" + "\n".join(lines) + "\n"
    log = tmp_path / "log.csv"
    log.write_text(log_text)
    proc = _cli("identify", "--log", log, "--out", tmp_path / "identified.toml")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f"line {_line_of(log_text, ',nan,')}, column q_link_1" in proc.stderr, proc.stderr
