"""The tuning script: bad input exits 2 with one line, outputs are never overwritten, resume is exact."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jneedle
from jneedle import checkpoints

SCRIPT = os.path.join(os.path.dirname(__file__), os.pardir, "tuning", "optimize_gains.py")
from jneedle.cli import tune as optimize_gains  # noqa: E402  (the program behind tuning/optimize_gains.py)


def _short_scenario(tmp_path, num_steps=300):
    """The obstacle example cut to a short horizon (3 mm of insertion)."""
    with open("examples/scenarios/obstacle.json") as handle:
        data = json.load(handle)
    data["num_steps"] = num_steps
    data["name"] = "short"
    filename = tmp_path / "short.json"
    filename.write_text(json.dumps(data))
    return str(filename)


def _run(*args):
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=600)


_TUNE_FLAGS = ["--x64", "--steps", "4", "--batch", "2", "--val-batch", "2", "--test-batch", "2", "--pairs", "2",
               "--validate-every", "1", "--checkpoint-every", "1", "--no-plots"]


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_bad_scenario_file_exits_2_with_one_line(tmp_path, capsys):
    with open("examples/scenarios/obstacle.json") as handle:
        data = json.load(handle)
    data["obstacles"][0]["radius"] = -5.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    result = _run("--scenario", str(bad), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "`obstacles[0].radius`" in lines[0] and "-5" in lines[0], result.stderr
    assert not (tmp_path / "out").exists()
    # A missing file in this process (the script's exit status is checked above): the same main, the same exit
    # (--x64, the suite's precision: the programs main compiles on its way are the ones later tests reuse).
    try:
        with pytest.raises(SystemExit) as missing:
            optimize_gains.main(["--scenario", str(tmp_path / "none.json"), "--x64"])
    finally:
        jax.config.update("jax_enable_x64", True)  # main sets the precision (--x64) before reading the file
    assert missing.value.code == 2 and "cannot read the scenario file" in capsys.readouterr().err


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_bad_flags_exit_2(capsys):
    result = _run("--steps", "-1")  # the script itself, once
    assert result.returncode == 2 and "error" in result.stderr
    # The rest in this process (a fresh interpreter per flag cost 2 s each): the same main, the same exit.
    for flags in (["--batch", "0"], ["--lr", "0"], ["--tune", "all"], ["--resume"], ["--lr", "inf"],
                  ["--lr", "nan"], ["--clip", "inf"], ["--damping", "inf"], ["--sigma-path", "0"],
                  ["--estimator", "adjoint"], ["--test-batch", "1"], ["--init", "straight", "--tune", "gains"],
                  ["--scenario", "planning-x"]):
        try:
            with pytest.raises(SystemExit) as exit_:
                optimize_gains.main(flags)
        finally:
            jax.config.update("jax_enable_x64", True)  # main sets the precision (--x64) before some checks
        assert exit_.value.code == 2, flags
        assert "error" in capsys.readouterr().err, flags


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_existing_out_is_refused_and_default_out_is_numbered(tmp_path, monkeypatch, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "result.json").write_text("{}")
    # In this process (a fresh interpreter only to see a refusal cost 7 s): the same main, the same exit.
    # The short run's scenario and flags: what main builds before it refuses is what reference_run reuses.
    try:
        with pytest.raises(SystemExit) as exit_:
            optimize_gains.main(["--scenario", _short_scenario(tmp_path), *_TUNE_FLAGS, "--out", str(out)])
    finally:
        jax.config.update("jax_enable_x64", True)  # main sets the precision (--x64) before the refusal
    assert exit_.value.code == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert (out / "result.json").read_text() == "{}"
    args = optimize_gains.parse_args([])
    monkeypatch.chdir(tmp_path)
    first = optimize_gains.create_out(args, "case", {})
    assert optimize_gains.create_out(args, "case", {}) == first + "-2"


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted short run (in this process: later runs reuse its compiled code)."""
    folder = tmp_path_factory.mktemp("reference")
    scenario = _short_scenario(folder)
    out = folder / "run"
    assert optimize_gains.main(["--scenario", scenario, *_TUNE_FLAGS, "--out", str(out)]) == 0
    return scenario, out, json.loads((out / "result.json").read_text())


def _same_result(out, reference):
    got = json.loads((out / "result.json").read_text())
    for field in ("parameters", "loss_history", "selection", "test"):
        assert got[field] == reference[field], field
    assert len(got["loss_history"]) == 4


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_uninterrupted_result(reference_run, tmp_path, monkeypatch, capsys):
    scenario, _, reference = reference_run
    out = tmp_path / "broken"
    # Ctrl-C after step 2: the step finishes, a checkpoint is saved and the message says how to resume.
    import signal

    original = optimize_gains.progress_line

    def interrupt(state, *args):
        if state.step == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return original(state, *args)

    monkeypatch.setattr(optimize_gains, "progress_line", interrupt)
    assert optimize_gains.main(["--scenario", scenario, *_TUNE_FLAGS, "--out", str(out)]) == 130
    message = capsys.readouterr().err
    assert "interrupted after step 2" in message and "--resume" in message
    monkeypatch.setattr(optimize_gains, "progress_line", original)
    assert not (out / "result.json").exists()
    assert optimize_gains.main(["--scenario", scenario, *_TUNE_FLAGS, "--out", str(out), "--resume"]) == 0
    _same_result(out, reference)


@pytest.mark.slow
def test_tuning_killed_with_sigkill_resumes_to_the_same_result(reference_run, tmp_path, capsys):
    import signal
    import time

    scenario, _, reference = reference_run
    out = tmp_path / "killed"
    process = subprocess.Popen([sys.executable, SCRIPT, "--scenario", scenario, *_TUNE_FLAGS, "--out", str(out)],
                               stdout=subprocess.PIPE, text=True)
    for line in process.stdout:
        if line.startswith("step    2/4"):
            break
    time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (out / "result.json").exists()
    assert optimize_gains.main(["--scenario", scenario, *_TUNE_FLAGS, "--out", str(out), "--resume"]) == 0
    assert "resuming from step" in capsys.readouterr().out
    _same_result(out, reference)
    assert not [name for name in os.listdir(out) if name.endswith(".tmp")]


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_resume_refuses_another_configuration(reference_run, tmp_path, capsys):
    import shutil

    scenario, out, _ = reference_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    with pytest.raises(SystemExit) as exit_info:
        optimize_gains.main(["--scenario", scenario, *_TUNE_FLAGS, "--out", str(copy), "--resume", "--seed", "1"])
    assert exit_info.value.code == 2
    assert "another configuration" in capsys.readouterr().err


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    import jax.numpy as jnp
    import optax

    params = {"a": jnp.arange(3.0), "b": {"c": jnp.asarray(2.5, jnp.float32)}}
    optimizer = optax.adam(0.1)
    best = {"a": jnp.arange(3.0) * 0.1, "b": {"c": jnp.asarray(-1.5, jnp.float32)}}
    validation = ({"step": -1, "objective": 3.0, "feasible": True, "reason": None},
                  {"step": 5, "objective": float("inf"), "feasible": False, "reason": "out of reach"})
    state = checkpoints.TuningState(step=7, params=params, opt_state=optimizer.init(params),
                                    history=({"loss": 1.0},), best_params=best, best_step=5, best_objective=2.25,
                                    validation=validation)
    filename = tmp_path / "c.npz"
    checkpoints.save_checkpoint(filename, state, "run-1")
    loaded = checkpoints.load_checkpoint(filename, params, optimizer.init(params), "run-1")
    assert loaded.step == 7 and loaded.history == ({"loss": 1.0},)
    assert loaded.best_step == 5 and loaded.best_objective == 2.25
    assert loaded.validation[0] == validation[0] and loaded.validation[1]["objective"] == float("inf")
    for a, b in zip(jax_leaves(best), jax_leaves(loaded.best_params)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    for a, b in zip(*(jax_leaves(x) for x in ((state.params, state.opt_state), (loaded.params, loaded.opt_state)))):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    with pytest.raises(checkpoints.CheckpointError, match="another configuration"):
        checkpoints.load_checkpoint(filename, params, optimizer.init(params), "run-2")
    other = {"a": jnp.arange(4.0), "b": {"c": jnp.asarray(2.5, jnp.float32)}}
    with pytest.raises(checkpoints.CheckpointError, match="array 0"):
        checkpoints.load_checkpoint(filename, other, optimizer.init(other), "run-1")
    (tmp_path / "junk.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoints.CheckpointError, match="cannot read"):
        checkpoints.load_checkpoint(tmp_path / "junk.npz", params, optimizer.init(params), "run-1")


def jax_leaves(tree):
    import jax

    return [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]


@pytest.mark.slow
def test_smoke_run_of_the_default_scenario(tmp_path):
    """What CI promises: the default job end to end (2 steps, 2 needles), every output written."""
    result = _run("--steps", "2", "--batch", "2", "--val-batch", "2", "--test-batch", "4", "--pairs", "2",
                  "--out", str(tmp_path / "smoke"))
    assert result.returncode == 0, result.stderr
    assert "step    2/2" in result.stdout and "held-out test batch of 4 needles" in result.stdout
    assert "compiling" in result.stdout and "validation untuned" in result.stdout
    for metric in ("objective", "target_error", "success", "collided", "margin_violated"):
        assert any(line.strip().startswith(metric) and line.rstrip().endswith(
            ("improved", "no significant change", "worse")) for line in result.stdout.splitlines()), metric
    files = set(os.listdir(tmp_path / "smoke"))
    assert {"config.json", "checkpoint.npz", "result.json", "tuned_scenario.json", "paths.png", "loss.png"} <= files
    data = json.loads((tmp_path / "smoke" / "result.json").read_text())
    assert len(data["loss_history"]) == 2
    for row in ("untuned", "tuned"):
        assert np.isfinite(data["test"][row]["rmse_mean"]) and data["test"][row]["needles"] == 4
    assert data["scenario"]["name"] == "two_obstacles" and data["config"]["estimator"] == "pathwise"
    # never worse than the untuned start on validation, by construction
    selection = data["selection"]
    assert selection["validation_objective"]["tuned"] <= selection["validation_objective"]["untuned"]
    # the tuned scenario file is ready to run: it loads, and its setup is the selected one
    tuned = jneedle.load_scenario(tmp_path / "smoke" / "tuned_scenario.json")
    assert float(tuned.scenario.k1) == pytest.approx(data["parameters"]["tuned"]["k1"])


_WRITER = r"""
import sys, numpy as np, jax.numpy as jnp, optax
import jneedle
from jneedle import checkpoints
params = {"big": jnp.arange(2_000_000.0)}
optimizer = optax.adam(0.1)
step = 0
while True:
    step += 1
    params = {"big": params["big"] + 1}
    state = checkpoints.TuningState(step=step, params=params, opt_state=optimizer.init(params))
    checkpoints.save_checkpoint(sys.argv[1], state, "kill-test")
    print(step, flush=True)
"""


@pytest.mark.slow
def test_sigkill_mid_write_leaves_a_loadable_checkpoint(tmp_path):
    """A writer killed at random moments (16 MB checkpoints, mostly mid-write) never leaves a broken file."""
    import signal
    import time

    import jax.numpy as jnp
    import optax

    filename = tmp_path / "checkpoint.npz"
    template = {"big": jnp.zeros(2_000_000, jnp.float32)}  # the writer runs in float32
    optimizer = optax.adam(0.1)
    rng = np.random.default_rng(0)
    for trial in range(4):
        process = subprocess.Popen([sys.executable, "-c", _WRITER, str(filename)], stdout=subprocess.PIPE, text=True)
        assert process.stdout.readline()  # at least one checkpoint is complete
        time.sleep(rng.uniform(0.0, 0.3))
        process.send_signal(signal.SIGKILL)
        process.wait()
        state = checkpoints.load_checkpoint(filename, template, optimizer.init(template), "kill-test")
        assert state.step >= 1
        np.testing.assert_array_equal(np.asarray(state.params["big"])[:3], np.arange(3.0) + state.step)
