"""A reader that goes away early (``fjm-codegen ... | head``) ends the run quietly.

Each command runs as a real subprocess whose stdout is a pipe; the read end is
closed at once, before the command prints anything, so its first write to
stdout fails with EPIPE. The command must then exit with 141 (128 + SIGPIPE,
what a shell reports for a process killed by a broken pipe) and print no
traceback.
"""
import subprocess
import sys

import pytest

from fjm_codegen.cli.main import EXIT_BROKEN_PIPE


def run_into_closed_pipe(args, cwd):
    proc = subprocess.Popen([sys.executable, "-m", "fjm_codegen", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line is written
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err.decode()


@pytest.mark.parametrize("args", [
    # a stale (here: empty) tree: the diff of every generated file goes to stdout
    ["generate", "--check", "--out", "empty"],
    # the CSV is written through a file opened on /dev/stdout, not through sys.stdout
    ["simulate", "--task", "angle", "--horizon", "0.2", "--out", "/dev/stdout"],
], ids=["generate_check_diff", "simulate_csv_to_stdout"])
def test_closed_pipe_exits_quietly(args, tmp_path):
    (tmp_path / "empty").mkdir()
    code, err = run_into_closed_pipe(args, tmp_path)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert code == EXIT_BROKEN_PIPE == 141
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]  # --check wrote nothing

