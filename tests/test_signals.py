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
