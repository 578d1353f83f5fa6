"""The tuning script under failure (issue 12): bad settings, diverging steps, signals, corrupt or stuck folders.

Every run is tiny (100 control periods, 2 needles, gains by random search,
float64 like the rest of the suite) and, but for the two real-signal tests,
in this process, so that the compiled rollouts are shared.
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

from jneedle import checkpoints, tuning

SCRIPT = os.path.join(os.path.dirname(__file__), os.pardir, "tuning", "optimize_gains.py")
from jneedle.cli import tune as optimize_gains  # noqa: E402  (the program behind tuning/optimize_gains.py)

FLAGS = ["--x64", "--steps", "3", "--batch", "2", "--val-batch", "2", "--test-batch", "2", "--pairs", "2",
         "--validate-every", "1", "--checkpoint-every", "1", "--no-plots", "--tune", "gains",
         "--estimator", "random_search"]


def _scenario_file(folder, **uncertainty):
    """The obstacle example cut to 100 control periods (1 mm of insertion), uncertainty overridden."""
    with open("examples/scenarios/obstacle.json") as handle:
        data = json.load(handle)
    data.update(num_steps=100, name="tiny")
    data["uncertainty"].update(uncertainty)
    filename = os.path.join(folder, f"tiny-{len(os.listdir(folder))}.json")
    with open(filename, "w") as handle:
        json.dump(data, handle)
    return filename


def _main(*argv):
    """``main(argv)``'s exit status, whether returned or raised (``fail`` raises SystemExit)."""
    try:
        return optimize_gains.main(list(argv))
    except SystemExit as error:
        return error.code


def _one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("optimize_gains: error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished run: (scenario file, its folder, its result)."""
    folder = tmp_path_factory.mktemp("finished")
    scenario = _scenario_file(str(folder))
    out = folder / "run"
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out)) == 0
    return scenario, out, json.loads((out / "result.json").read_text())


def _copy(out, tmp_path, name="copy", files=None):
    copy = tmp_path / name
    if files is None:
        shutil.copytree(out, copy)
    else:
        copy.mkdir()
        for file in files:
            shutil.copy(out / file, copy / file)
    return copy


def _same_result(out, reference, steps=3):
    got = json.loads((out / "result.json").read_text())
    for field in ("parameters", "loss_history", "selection", "test"):
        assert got[field] == reference[field], field
    assert len(got["loss_history"]) == steps


def _checkpoint_step(out):
    with np.load(out / "checkpoint.npz") as data:
        return json.loads(bytes(data["header"]).decode())["step"]


# (2) Bad settings are refused before anything compiles, with one line naming the flag or field.

@pytest.mark.parametrize("flags, expected", [
    (["--lr", "1e6"], "--lr must be finite and in (0, 1]"), (["--lr", "inf"], "got inf"),
    (["--lr", "nan"], "got nan"), (["--lr", "0"], "--lr must be finite and in (0, 1]"),
    (["--lr-path", "100"], "--lr-path must be finite and in (0, 10] mm"), (["--damping", "inf"], "--damping"),
    (["--damping", "-1"], "--damping must be finite and in [0, 1] mm/rad"), (["--clip", "inf"], "--clip"),
    (["--clip", "0"], "--clip must be finite and in (0, inf)"), (["--sigma-gains", "5"], "--sigma-gains"),
    (["--sigma-path", "nan"], "--sigma-path"), (["--steps", "-1"], "--steps must be >= 0, got -1"),
    (["--batch", "0"], "--batch must be >= 1"), (["--tune", "all"], "--tune: invalid choice: 'all'"),
    (["--steps", "three"], "--steps: invalid int value: 'three'"), (["--resume"], "--resume needs --out"),
])
def test_bad_flags_give_one_line_and_exit_2(flags, expected, tmp_path, capsys):
    out = [] if flags == ["--resume"] else ["--out", str(tmp_path / "out")]
    assert _main(*flags, *out) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert expected in line, line
    if flags[-1][0].isdigit():
        assert f"got {float(flags[-1]):g}" in line, line
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize("field, value, allowed", [
    ("offset_std", 50.0, "[0, 0.371] mm"),
    ("heading_std", 0.5, "[0, 0.0867] rad"),
    ("noise_std", 5.0, "[0, 1] mm"),
    ("offset_std", -1.0, None),
    ("kappa_spread", 1.0, None),
])
@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_bad_uncertainty_is_refused_before_compiling(field, value, allowed, tmp_path, capsys):
    scenario = _scenario_file(str(tmp_path), **{field: value})
    out = tmp_path / "out"
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out)) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"uncertainty.{field}" in line and f"{value:g}" in line, line
    if allowed:
        assert allowed in line, line
    assert not out.exists()


def test_uncertainty_check_names_the_field_in_the_library():
    from jneedle import scenarios

    scenario = scenarios.tuning_scenarios()["two_obstacles"]
    tuning.Uncertainty().check(scenario)
    for bad, field in ((tuning.Uncertainty(offset_std=5.0), "offset_std"),
                       (tuning.Uncertainty(noise_std=1e30), "noise_std"),
                       (tuning.Uncertainty(heading_std=float("inf")), "heading_std"),
                       (tuning.Uncertainty(kappa_spread=1.5), "kappa_spread")):
        with pytest.raises(ValueError, match=f"uncertainty.{field}"):
            tuning.problem_from_scenario(scenario, uncertainty=bad)
    # A straight entry has no tube to leave and no start to fall behind: large offsets are fine.
    tuning.Uncertainty(offset_std=5.0).check(scenarios.tuning_scenarios()["straight_line"])


# (2) A step whose loss, metrics or parameters are not finite stops the run; the last good checkpoint stays.

def _poisoned(step, what):
    """``make_random_search_update`` whose step ``step`` returns a non-finite ``what``."""
    import jax
    import jax.numpy as jnp

    original = tuning.make_random_search_update

    def make(problem, population):
        update, calls = original(problem, population), [0]

        def poisoned(params, opt_state, key):
            params, opt_state, metrics = update(params, opt_state, key)
            calls[0] += 1
            if calls[0] == step:
                if what in ("loss", "rmse", "grad_norm"):
                    metrics = dict(metrics, **{what: jnp.nan})
                elif what == "params":
                    params = jax.tree.map(lambda x: x * jnp.inf, params)
                elif what == "gains":
                    params = dict(params, gains={"log_k1": params["gains"]["log_k1"] + 1e4,
                                                 "log_k2": params["gains"]["log_k2"]})
            return params, opt_state, metrics

        return poisoned

    return make


@pytest.mark.parametrize("what, reason", [
    ("loss", "the loss is NaN"), ("rmse", "the metric `rmse` is NaN"),
    ("params", "the parameter ['gains']['log_k1'] is not finite"), ("gains", "the gains overflowed (k1 = inf"),
])
def test_a_non_finite_step_stops_with_the_last_good_checkpoint(what, reason, finished, tmp_path, monkeypatch,
                                                               capfd):
    scenario, _, _ = finished
    out = tmp_path / "run"
    monkeypatch.setattr(tuning, "make_random_search_update", _poisoned(3, what))
    # (validations only at the start: they are not what is tested, and each costs a feasibility check)
    assert _main("--scenario", scenario, *FLAGS, "--validate-every", "5", "--out", str(out)) == 1
    err = capfd.readouterr().err
    line, = [line for line in err.splitlines() if line.startswith("optimize_gains:")]
    assert line.startswith(f"optimize_gains: stopped at step 3: {reason}"), line
    assert "the last good checkpoint (step 2) is kept" in line and str(out / "checkpoint.npz") in line, line
    result = json.loads((out / "result.json").read_text())
    assert result["stopped"]["step"] == 3 and reason in result["stopped"]["reason"]
    assert result["stopped"]["last_good_step"] == 2 and len(result["loss_history"]) == 2
    assert result["selection"]["selected"] is None and "test" not in result
    assert _checkpoint_step(out) == 2  # the bad state was never saved


def test_a_non_finite_gradient_only_skips_its_step(finished, tmp_path, monkeypatch):
    """apply_if_finite's job: a NaN gradient norm (a skipped step) is no reason to stop."""
    scenario, _, _ = finished
    monkeypatch.setattr(tuning, "make_random_search_update", _poisoned(2, "grad_norm"))
    assert _main("--scenario", scenario, *FLAGS, "--out", str(tmp_path / "run")) == 0


def test_optimize_stops_on_request_and_on_a_non_finite_step():
    """The library side, with a pure-Python update (nothing compiles)."""
    import jax

    params = {"gains": {"log_k1": np.log(100.0), "log_k2": np.log(20.0)}, "path": np.zeros((2, 3))}
    calls = []

    def update(params, opt_state, key, nan_at=None):
        calls.append(1)
        loss = np.nan if len(calls) == nan_at else 1.0
        # A NaN gradient norm alone is no reason to stop (apply_if_finite skips such steps).
        return jax.tree.map(lambda x: x + 0.01, params), opt_state, {"loss": loss, "grad_norm": np.nan}

    state, saved = checkpoints.TuningState(step=0, params=params, opt_state=()), []
    requests = iter([False, False, True])  # asked before steps 1, 2 and 3
    stopped = tuning.optimize(update, state, steps=5, key=jax.random.key(0), save=saved.append,
                              should_stop=lambda: next(requests))
    assert stopped.step == 2 and [s.step for s in saved] == [2]

    calls.clear()
    saved.clear()
    with pytest.raises(tuning.NonFiniteStep, match="step 3: the loss is NaN") as stop:
        tuning.optimize(lambda *args: update(*args, nan_at=3), state, steps=5, key=jax.random.key(0),
                        save=saved.append)
    assert stop.value.step == 3 and stop.value.state.step == 2 and [s.step for s in saved] == [2]


def test_a_checkpoint_never_holds_non_finite_values(tmp_path):
    import jax.numpy as jnp
    import optax

    params = {"a": jnp.array([1.0, jnp.nan])}
    state = checkpoints.TuningState(step=1, params=params, opt_state=optax.adam(0.1).init(params))
    with pytest.raises(ValueError, match="NaN or infinite"):
        checkpoints.save_checkpoint(tmp_path / "c.npz", state)
    assert not os.listdir(tmp_path)


# (3) Signals: the flag, the current step finished and saved, a second signal exits at once.

class _Exited(Exception):
    def __init__(self, code, message):
        super().__init__(message)
        self.code, self.message = code, message


@pytest.fixture
def hard_exit(monkeypatch):
    """``os._exit`` of the handlers, as an exception this process survives."""
    def fake(code, message):
        raise _Exited(code, message)

    monkeypatch.setattr(optimize_gains, "_hard_exit", fake)


def _signal_at(monkeypatch, module, name, *signals, when=lambda *args: True):
    original = getattr(module, name)

    def hooked(*args, **kwargs):
        if when(*args):
            for number in signals:
                os.kill(os.getpid(), number)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, hooked)
    return original


def test_sigint_finishes_the_step_saves_and_resumes_exactly(finished, tmp_path, monkeypatch, capfd):
    scenario, _, reference = finished
    out = tmp_path / "run"
    _signal_at(monkeypatch, optimize_gains, "progress_line", signal.SIGINT, when=lambda state, *args: state.step == 2)
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out)) == 130
    err = capfd.readouterr().err
    assert "SIGINT received: stopping after the current step" in err
    assert f"interrupted after step 2 (SIGINT); checkpoint saved to {out / 'checkpoint.npz'}" in err
    assert f"--out {out} --resume" in err
    assert _checkpoint_step(out) == 2 and not (out / "result.json").exists()
    monkeypatch.undo()
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out), "--resume") == 0
    _same_result(out, reference)


def test_a_second_signal_exits_at_once_without_saving(finished, tmp_path, monkeypatch, capfd, hard_exit):
    scenario, _, _ = finished
    out = tmp_path / "run"
    _signal_at(monkeypatch, optimize_gains, "progress_line", signal.SIGINT, signal.SIGINT,
               when=lambda state, *args: state.step == 2)
    with pytest.raises(_Exited) as exited:
        _main("--scenario", scenario, *FLAGS, "--out", str(out))
    assert exited.value.code == 130
    message = exited.value.message
    assert message.startswith("optimize_gains: second SIGINT: exiting at once, without saving")
    assert "the last checkpoint on disk is from step 1" in message and "--resume" in message
    assert "saved to" not in capfd.readouterr().err
    assert _checkpoint_step(out) == 1


def test_a_signal_before_the_first_checkpoint_says_how_to_start_again(finished, tmp_path, monkeypatch, hard_exit):
    scenario, _, _ = finished
    out = tmp_path / "run"
    _signal_at(monkeypatch, tuning, "initial_state", signal.SIGTERM)
    with pytest.raises(_Exited) as exited:
        _main("--scenario", scenario, *FLAGS, "--out", str(out))
    assert exited.value.code == 143
    assert "interrupted by SIGTERM before training; no checkpoint was written" in exited.value.message
    assert exited.value.message.endswith(f"--out {out} --resume")
    assert os.listdir(out) == ["config.json"]


def test_a_signal_during_the_held_out_evaluation_prints_the_resume_command(finished, tmp_path, monkeypatch,
                                                                           hard_exit):
    scenario, _, _ = finished
    out = tmp_path / "run"
    _signal_at(monkeypatch, tuning, "held_out_test", signal.SIGINT)
    with pytest.raises(_Exited) as exited:
        _main("--scenario", scenario, *FLAGS, "--out", str(out))
    assert exited.value.code == 130
    assert "during the held-out evaluation" in exited.value.message
    assert "the last checkpoint on disk is from step 3" in exited.value.message
    assert exited.value.message.endswith(f"--out {out} --resume")
    assert _checkpoint_step(out) == 3


def _start(scenario, out, *extra, env=None):
    return subprocess.Popen([sys.executable, SCRIPT, "--scenario", scenario, *FLAGS, *extra, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def _wait_for(process, prefix):
    lines = []
    for line in process.stdout:
        lines.append(line)
        if line.startswith(prefix):
            return lines
    raise AssertionError(f"no line {prefix!r} in:\n{''.join(lines)}")


@pytest.mark.slow
def test_real_sigint_during_the_first_compile_exits_130_and_the_folder_resumes(finished, tmp_path):
    """No segfault, nothing swallowed: the handler only records the signal; the folder starts again from step 0."""
    scenario, _, reference = finished
    out = tmp_path / "run"
    # No persistent compilation cache (a developer's), so that the validation rollout really compiles
    # while the signal lands.
    env = {name: value for name, value in os.environ.items() if name != "JAX_COMPILATION_CACHE_DIR"}
    process = _start(scenario, out, env=env)
    _wait_for(process, "validating the untuned scenario")
    process.send_signal(signal.SIGINT)
    rest = process.stdout.read()
    assert process.wait(timeout=300) == 130, rest
    assert "interrupted by SIGINT before training; no checkpoint was written" in rest, rest
    assert os.listdir(out) == ["config.json"]
    # A plain rerun refuses the folder; --resume starts it from step 0 (its config matches).
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out)) == 2
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out), "--resume") == 0
    _same_result(out, reference)


@pytest.mark.slow
def test_real_sigterm_during_training_saves_and_exits_143(finished, tmp_path):
    scenario, _, _ = finished
    out = tmp_path / "run"
    process = _start(scenario, out, "--steps", "40")  # steps left when the signal lands
    _wait_for(process, "step    1/40")
    process.send_signal(signal.SIGTERM)
    rest = process.stdout.read()
    assert process.wait(timeout=300) == 143, rest
    assert "SIGTERM received" in rest and "checkpoint saved to" in rest and "--resume" in rest, rest
    assert 1 <= _checkpoint_step(out) < 40 and not (out / "result.json").exists()


# (5) A corrupt checkpoint: one line naming the file, exit 2, nothing overwritten.

def _rewrite(filename, change):
    """The checkpoint with its arrays (and header) changed by ``change(arrays, header)``, saved as np.savez does."""
    with np.load(filename) as data:
        arrays = {name: data[name] for name in data.files}
    header = json.loads(bytes(arrays.pop("header")).decode())
    change(arrays, header)
    with open(filename, "wb") as handle:
        np.savez(handle, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), **arrays)


def _flip_byte(filename):
    data = bytearray(open(filename, "rb").read())
    data[data.index(b"jneedle-tuning-checkpoint") + 3] ^= 0xFF
    open(filename, "wb").write(bytes(data))


CORRUPTIONS = {
    "truncated": (lambda f: open(f, "r+b").truncate(os.path.getsize(f) // 2), "cannot read"),
    "missing its tail": (lambda f: open(f, "r+b").truncate(os.path.getsize(f) - 20), "cannot read"),
    "one flipped byte": (_flip_byte, "cannot read"),
    "empty": (lambda f: open(f, "wb").close(), "cannot read"),
    "not a checkpoint": (lambda f: open(f, "wb").write(b"junk"), "cannot read"),
    "a missing leaf": (lambda f: _rewrite(f, lambda arrays, header: arrays.pop("params.gains.log_k2")),
                       "missing ['params.gains.log_k2']"),
    "a NaN leaf": (lambda f: _rewrite(f, lambda arrays, header: arrays.update(
        **{"params.gains.log_k1": np.full_like(arrays["params.gains.log_k1"], np.nan)})),
        "holds NaN or infinite values"),
    "a header of the wrong type": (lambda f: _rewrite(f, lambda arrays, header: header.update(step="3")),
                                   "`step` must be an int >= 0"),
}


@pytest.mark.parametrize("corruption", CORRUPTIONS)
def test_a_corrupt_checkpoint_is_refused_and_left_as_it_is(corruption, finished, tmp_path, capsys):
    scenario, out, _ = finished
    copy = _copy(out, tmp_path)
    corrupt, expected = CORRUPTIONS[corruption]
    corrupt(copy / "checkpoint.npz")
    before = {name: (copy / name).read_bytes() for name in os.listdir(copy)}
    assert _main("--scenario", scenario, *FLAGS, "--out", str(copy), "--resume") == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(copy / "checkpoint.npz") in line and expected in line, line
    assert {name: (copy / name).read_bytes() for name in os.listdir(copy)} == before


# (8) Output folders: never shared, never outside runs/, never stuck; write failures say so.

@pytest.mark.parametrize("name, expected", [
    ("/../../escaped", "_.._.._escaped"), ("..hidden", "hidden"), ("a b/c\\d", "a_b_c_d"), ("", "scenario"),
    ("...", "scenario"), ("ok-name_1.2", "ok-name_1.2"), ("x" * 200, "x" * optimize_gains.MAX_NAME),
])
def test_default_folder_names_are_sanitized(name, expected, tmp_path, monkeypatch):
    assert optimize_gains.safe_name(name) == expected
    monkeypatch.chdir(tmp_path)
    out = optimize_gains.create_out(optimize_gains.parse_args([]), name, {"x": 1})
    assert os.path.realpath(out).startswith(str(tmp_path / "runs") + os.sep)
    assert json.loads(open(os.path.join(out, "config.json")).read()) == {"x": 1}


def test_output_folders_are_claimed_atomically(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = optimize_gains.parse_args([])
    os.makedirs("runs/tune-case")  # made by another run an instant ago: the next number is taken
    assert optimize_gains.create_out(args, "case", {}) == "runs/tune-case-2"
    explicit = optimize_gains.parse_args(["--out", str(tmp_path / "empty")])
    (tmp_path / "empty").mkdir()
    optimize_gains.create_out(explicit, "case", {"run": 1})
    # A second run that found the folder still empty (the claim happened after its look) fails on the claim.
    monkeypatch.setattr(optimize_gains.os, "listdir", lambda path: [])
    with pytest.raises(SystemExit) as exit_info:
        optimize_gains.create_out(explicit, "case", {"run": 2})
    assert exit_info.value.code == 2 and "just taken by another run" in _one_error_line(capsys.readouterr().err)
    assert json.loads((tmp_path / "empty" / "config.json").read_text()) == {"run": 1}


def _failing(name, after=0):
    """``jneedle.io.write_bytes_atomic`` out of space for the files called ``name`` after ``after`` writes."""
    from jneedle import io

    original, writes = io.write_bytes_atomic, []

    def write(path, data):
        if os.path.basename(path) == name:
            writes.append(path)
            if len(writes) > after:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(path, data)

    return write


@pytest.mark.parametrize("where", ["explicit", "default", "config"])
def test_an_unwritable_out_gives_one_line_and_exit_2(where, finished, tmp_path, monkeypatch, capsys):
    from jneedle import io

    scenario, _, _ = finished
    monkeypatch.chdir(tmp_path)
    out = ["--out", str(tmp_path / "out")] if where != "default" else []
    if where == "config":
        monkeypatch.setattr(io, "write_bytes_atomic", _failing("config.json"))
    else:
        def read_only(path, *args, **kwargs):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), path)

        monkeypatch.setattr(optimize_gains.os, "mkdir", read_only)
        monkeypatch.setattr(optimize_gains.os, "makedirs", read_only)
    assert _main("--scenario", scenario, *FLAGS, *out) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "cannot create the output folder" in line and os.strerror(
        errno.ENOSPC if where == "config" else errno.EROFS) in line, line
    assert not os.listdir(tmp_path)  # nothing left behind, not even an empty claim


@pytest.mark.parametrize("file, steps_on_disk", [("checkpoint.npz", 1), ("result.json", 3)])
def test_a_full_disk_stops_with_one_line_and_the_last_checkpoint_intact(file, steps_on_disk, finished, tmp_path,
                                                                        monkeypatch, capsys):
    from jneedle import io

    scenario, _, _ = finished
    out = tmp_path / "run"
    # The checkpoint of step 2 (the third: steps 0, 1, 2), or result.json after the last step.
    write = _failing(file, after=2 if file == "checkpoint.npz" else 0)
    monkeypatch.setattr(io, "write_bytes_atomic", write)
    assert _main("--scenario", scenario, *FLAGS, "--out", str(out)) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert f"cannot write {out / file} (No space left on device)" in line, line
    assert f"the last checkpoint on disk is from step {steps_on_disk}" in line and "--resume" in line, line
    assert _checkpoint_step(out) == steps_on_disk


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
def test_a_folder_with_only_its_config_resumes_from_step_0(finished, tmp_path, capsys):
    scenario, out, reference = finished
    stuck = _copy(out, tmp_path, "stuck", files=["config.json"])  # SIGKILL during the first compile
    assert _main("--scenario", scenario, *FLAGS, "--out", str(stuck)) == 2  # a plain rerun: pass --resume
    assert "pass --resume" in _one_error_line(capsys.readouterr().err)
    assert _main("--scenario", scenario, *FLAGS, "--out", str(stuck), "--resume") == 0
    assert "starting the run from step 0" in capsys.readouterr().out
    _same_result(stuck, reference)
    # ... but only its own run's; and a folder with neither file is no run folder.
    other = _copy(out, tmp_path, "other", files=["config.json"])
    assert _main("--scenario", scenario, *FLAGS, "--seed", "1", "--out", str(other), "--resume") == 2
    assert "another configuration" in _one_error_line(capsys.readouterr().err)
    (tmp_path / "nothing").mkdir()
    assert _main("--scenario", scenario, *FLAGS, "--out", str(tmp_path / "nothing"), "--resume") == 2
    assert "neither checkpoint.npz nor config.json" in _one_error_line(capsys.readouterr().err)


# (10) Resuming a finished run.

def test_resuming_a_finished_run_with_fewer_steps_is_refused(finished, tmp_path, capsys):
    scenario, out, _ = finished
    copy = _copy(out, tmp_path)
    before = {name: (copy / name).read_bytes() for name in os.listdir(copy)}
    assert _main("--scenario", scenario, *FLAGS, "--out", str(copy), "--resume", "--steps", "1") == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "--steps 1 is fewer than the 3 steps" in line and str(copy / "checkpoint.npz") in line, line
    assert {name: (copy / name).read_bytes() for name in os.listdir(copy)} == before


def test_resuming_a_finished_run_with_the_same_steps_redoes_the_evaluation(finished, tmp_path, capsys):
    scenario, out, reference = finished
    copy = _copy(out, tmp_path)
    checkpoint = (copy / "checkpoint.npz").read_bytes()
    (copy / "result.json").unlink()
    assert _main("--scenario", scenario, *FLAGS, "--out", str(copy), "--resume") == 0
    assert "the checkpoint has done all 3 steps: redoing the held-out evaluation" in capsys.readouterr().out
    _same_result(copy, reference)
    assert (copy / "checkpoint.npz").read_bytes() == checkpoint  # not rewritten
