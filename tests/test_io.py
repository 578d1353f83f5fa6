"""Atomic writes and the example scripts, run as a user would."""

import json
import os
import subprocess
import sys

import pytest

from jneedle import io

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_write_json_atomic_roundtrip_and_permissions(tmp_path):
    target = tmp_path / "result.json"
    io.write_json_atomic(target, {"a": [1, 2.5]})
    assert json.loads(target.read_text()) == {"a": [1, 2.5]}
    umask = os.umask(0)
    os.umask(umask)
    assert (target.stat().st_mode & 0o777) == (0o666 & ~umask)
    io.write_json_atomic(target, {"b": 1})
    assert json.loads(target.read_text()) == {"b": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]  # no temporary left behind


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "result.json"
    io.write_json_atomic(target, {"kept": True})
    with pytest.raises(TypeError):
        io.write_json_atomic(target, {"bad": object()})  # not JSON-serializable: fails before writing
    with pytest.raises(TypeError):
        io.write_bytes_atomic(target, "not bytes")  # fails while writing the temporary file
    assert json.loads(target.read_text()) == {"kept": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def _run(args, tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_reproduce_paper_script_runs(tmp_path):
    out = tmp_path / "repro"
    result = _run(["examples/reproduce_paper.py", "--scenarios", "straight_line", "--ensemble", "2",
                   "--out", str(out)], tmp_path)
    assert result.returncode == 0, result.stderr
    assert "Table I" in result.stdout and "RMSE" in result.stdout
    table = json.loads((out / "table.json").read_text())
    assert table["straight_line"]["jneedle_median_mm"]["rmse"] < 0.081
    assert (out / "fig4_straight_line.png").stat().st_size > 10_000


def test_reproduce_paper_rejects_unknown_scenario(tmp_path, capsys):
    from jneedle.cli import reproduce  # the program behind examples/reproduce_paper.py

    # In this process (the script itself runs above; a fresh interpreter only to see a refusal cost 3 s).
    with pytest.raises(SystemExit) as exit_:
        reproduce.main(["--scenarios", "nope", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    assert "unknown scenario" in capsys.readouterr().err


@pytest.mark.slow
def test_open_loop_example_runs(tmp_path):
    result = _run(["examples/open_loop.py", "--out", str(tmp_path)], tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "open_loop.png").exists()


def test_json_is_strict_non_finite_becomes_null(tmp_path):
    import json

    from jneedle import io

    filename = tmp_path / "r.json"
    io.write_json_atomic(filename, {"clearance": float("inf"), "rows": [1.0, float("nan"), (2, -float("inf"))]})
    text = filename.read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text) == {"clearance": None, "rows": [1.0, None, [2, None]]}


def test_plain_writes_float32_values_as_their_shortest_decimals():
    import numpy as np

    from jneedle import io as jio

    value = np.float32(0.5686103)
    assert float(value) == 0.5686103105545044 and jio.plain(value) == 0.5686103
    assert np.float32(jio.plain(value)) == value  # reads back to the identical float32
    assert jio.plain(np.array([20.000002, 1.0], np.float32)) == [20.000002, 1.0]
    assert jio.plain(np.float64(0.5686103105545044)) == 0.5686103105545044  # float64 as it is
    assert jio.plain(np.zeros((0, 3), np.float32)) == []
