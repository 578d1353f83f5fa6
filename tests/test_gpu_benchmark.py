"""benchmarks/gpu.py runs without a GPU, and its CPU/GPU crossover is the first size where the GPU is faster."""

import json

import jax

from _reference import load_benchmark

gpu = load_benchmark("gpu")


def _row(platform, n, rate):
    return {"platform": platform, "n": n, "trajectory_steps_per_s": rate}


def test_crossover_is_the_smallest_size_timed_on_both_where_the_gpu_is_faster():
    rows = [_row("cpu", 1000, 4e6), _row("cpu", 10000, 4e6), _row("cpu", 100000, 3e6),
            _row("gpu", 1000, 1e6), _row("gpu", 10000, 5e6), _row("gpu", 100000, 2e8), _row("gpu", 1000000, 1e9)]
    assert gpu.crossover_n(rows) == 10000
    # The GPU ahead only at a size the CPU did not time: no crossover is claimed.
    assert gpu.crossover_n([_row("cpu", 1000, 4e6), _row("cpu", 10000, 4e6), _row("gpu", 1000, 1e6),
                            _row("gpu", 10000, 3e6), _row("gpu", 1000000, 1e9)]) is None
    # Equal rates are not "beats".
    assert gpu.crossover_n([_row("cpu", 8, 1.0), _row("gpu", 8, 1.0)]) is None
    assert gpu.crossover_n([_row("cpu", 8, 1.0)]) is None


def test_runs_on_the_cpu_alone_and_writes_its_rows(tmp_path, capsys):
    out = tmp_path / "gpu.json"
    assert gpu.main(["--sizes", "4,8", "--steps", "20", "--repeats", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    has_gpu = any(device.platform == "gpu" for device in jax.devices())
    assert result["platforms"] == (["cpu", "gpu"] if has_gpu else ["cpu"])
    cpu = [row for row in result["rows"] if row["platform"] == "cpu"]
    assert [row["n"] for row in cpu] == [4, 8]
    for row in cpu:
        assert row["steps"] == 20 and row["run_s"] > 0 and row["trajectory_steps_per_s"] > 0
        assert row["succeeded"] == 1.0
    if not has_gpu:
        assert result["crossover_N"] is None
        assert "no GPU in this process; CPU only" in capsys.readouterr().out
