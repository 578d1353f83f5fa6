"""Tunes a steering controller's parameters and the planned path, robustly over uncertain tissue, with honest before/after.

--controller picks the law: fl (the paper's feedback linearization, gains k1,
k2; the default), smc (sliding mode, Rucker et al. 2013: look-ahead and hold
band) or duty (duty cycling: lateral gain, look-ahead, heading correction);
every one with the same objectives, validation and test batches.

With no arguments: the built-in scenario ``two_obstacles`` (the paper's arc
around a 10 mm sphere, plus a 3 mm sphere 1 mm from the arc, inside the 2 mm
margin), tuning gains and path (a quintic Bezier fitted to the arc; entry
point, entry tangent and target fixed) for clearance, reach, tracking, target
error and rotation effort, over needles with +-10 % plant curvature, 0.1 mm
entry offsets and 5 mrad heading errors.

Each step estimates the gradient (--estimator: pathwise through a smooth
surrogate, the default; zeroth-order on the real loop; mixed) or, with
--estimator random_search, moves to the best of --pairs random candidates. Every --validate-every
steps the current setup is scored on a fixed validation batch with the real
controller (FL's exact law with hard saturation; the other laws' hard switching) and checked for reach;
the run returns the best feasible candidate, the untuned scenario included,
so it never ends worse than its start on validation. Before and after are
then measured on a separate test batch (--test-batch needles, not used for
training or selection), paired, with 95 % bootstrap intervals and a verdict
per metric. Writes into --out: config.json, checkpoint.npz (every
--checkpoint-every steps, atomically), result.json, tuned_scenario.json (the
selected setup as a ready-to-run scenario file), paths.png and loss.png.

Run: jneedle-tune [--scenario FILE.json|NAME] [--controller fl] [--tune both] [--estimator pathwise] [--steps 40] [--batch 8]
     [--seed 0] [--x64] [--out DIR] [--resume]
(installed by ``pip install .``), or ``python tuning/optimize_gains.py ...`` from a checkout: the same program.

Every flag and scenario value is checked before anything compiles (ranges in
--help; the uncertainty's in jneedle.tuning.Uncertainty.check). The output
folder is created atomically (two runs never share one); --resume continues
the run in --out from its checkpoint, or starts it from step 0 when the
folder holds only its config.json (a run stopped before its first
checkpoint). Ctrl-C (SIGINT) or SIGTERM during training finishes the current
step, saves a checkpoint and prints the command that resumes; a second signal
exits at once without saving. Before the first checkpoint and during the
final held-out evaluation a signal exits at once (nothing to finish), saying
what is on disk and how to start again.

Exit status: 0 done; 1 stopped early: a step's loss, metrics or parameters
were not finite (result.json says where and why, "stopped"; the last good
checkpoint is kept), or a file could not be written (the message names it; the
last checkpoint is intact); 2 bad input (one line on stderr, nothing
overwritten); 3 no feasible candidate (the untuned path is out of reach and no
step repaired it; result.json says why); 130 interrupted by SIGINT, 143 by
SIGTERM (the message says which checkpoint is on disk and how to resume).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import shlex
import signal
import sys
import threading
import time

DEFAULT_OUT = os.path.join("runs", "tune")
#: Chosen by the tables of benchmarks/tuning.py (docs/tuning.md): at equal rollouts pathwise is best or within
#: 12 % of the best on the three scenarios, and the cheapest per step.
DEFAULT_ESTIMATOR = "pathwise"

#: Integer flags: their least allowed value.
INT_FLAGS = {"steps": 0, "batch": 1, "val_batch": 2, "test_batch": 2, "truncate": 0, "degree": 3,
             "checkpoint_every": 0, "print_every": 1, "validate_every": 1, "pairs": 1}

#: Real-valued flags: ``(low, high, low allowed, unit, why the range)``; each must be finite.
FLOAT_FLAGS = {
    "lr": (0.0, 1.0, False, "", "Adam moves each log-gain by about --lr per step: 1 is already a factor "
                                "e = 2.7 per step"),
    "lr_path": (0.0, 10.0, False, "mm", "Adam moves each control point by about --lr-path mm per step"),
    "clip": (0.0, math.inf, False, "", "a gradient-norm bound"),
    "sigma_gains": (0.0, 1.0, False, "", "a perturbation of 1 in a log-gain is a factor e"),
    "sigma_path": (0.0, 10.0, False, "mm", "a perturbation of the control points"),
    "damping": (0.0, 1.0, True, "mm/rad", "the damped law leaves tracking errors below about "
                                          "damping / sin(theta) uncorrected"),
}

#: The longest scenario name kept in a default folder name.
MAX_NAME = 64


class _Parser(argparse.ArgumentParser):
    """argparse, but every error is one line ``optimize_gains: error: ...`` and exit 2 (no usage block)."""

    def error(self, message):
        fail(f"{message} (see --help)")


def _range_text(low, high, low_allowed, unit) -> str:
    interval = f"{'[' if low_allowed else '('}{low:g}, {'inf)' if math.isinf(high) else f'{high:g}]'}"
    return f"{interval}{f' {unit}' if unit else ''}"


def parse_args(argv=None) -> argparse.Namespace:
    parser = _Parser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--scenario", metavar="FILE.json|NAME", default="two_obstacles",
                        help="a scenario file (schema: docs/scenario-files.md), a built-in scenario by name (two_obstacles, "
                             "straight_line, obstacle, helix), or planning-SEED (a generated planning problem; "
                             "planning-6dof-SEED: one within a real needle's reach)")
    parser.add_argument("--controller", choices=("fl", "smc", "duty"), default="fl",
                        help="the law tuned: fl (feedback linearization, k1 and k2), smc (sliding mode: lookahead, "
                             "tolerance), duty (duty cycling: gain, lookahead, heading_gain); docs/tuning.md")
    parser.add_argument("--tune", choices=("gains", "path", "both"), default="both",
                        help="what to tune (gains: the controller's parameters)")
    parser.add_argument("--init", choices=("path", "straight"), default=None,
                        help="start from the scenario's path, or plan from the straight entry-to-target Bezier "
                             "(default: path; straight for a scenario file without a path)")
    parser.add_argument("--estimator", choices=("pathwise", "zeroth_order", "mixed", "random_search"),
                        default=DEFAULT_ESTIMATOR,
                        help="gradient estimator, or the derivative-free random search (benchmarks/tuning.py "
                             "compares them)")
    floats = {name: f"; in {_range_text(*spec[:4])}: {spec[4]}" for name, spec in FLOAT_FLAGS.items()}
    parser.add_argument("--pairs", type=int, default=8,
                        help="antithetic pairs of the zeroth-order estimator; candidates of the random search")
    parser.add_argument("--steps", type=int, default=40, help="optimizer steps")
    parser.add_argument("--batch", type=int, default=8, help="training needles per step")
    parser.add_argument("--val-batch", type=int, default=64, help="validation needles (fixed, for selection)")
    parser.add_argument("--validate-every", type=int, default=2, help="steps between validations")
    parser.add_argument("--test-batch", type=int, default=256, help="held-out test needles for before/after")
    parser.add_argument("--lr", type=float, default=0.05, help="Adam learning rate of the controller's log-parameters" + floats["lr"])
    parser.add_argument("--lr-path", type=float, default=0.5,
                        help="Adam learning rate of the control points (mm)" + floats["lr_path"])
    parser.add_argument("--clip", type=float, default=10.0, help="global gradient-norm clip" + floats["clip"])
    parser.add_argument("--sigma-gains", type=float, default=0.05,
                        help="zeroth-order smoothing scale of the controller's log-parameters" + floats["sigma_gains"])
    parser.add_argument("--sigma-path", type=float, default=0.5,
                        help="zeroth-order smoothing scale of the control points (mm)" + floats["sigma_path"])
    parser.add_argument("--truncate", type=int, default=200,
                        help="pathwise: truncated-backpropagation window (steps; 0: exact gradients, which "
                             "explode over long saturated horizons)")
    parser.add_argument("--damping", type=float, default=0.01,
                        help="pathwise: the surrogate's damped FL inversion epsilon (mm/rad)" + floats["damping"])
    parser.add_argument("--degree", type=int, default=5, help="Bezier degree fitted to a non-Bezier path")
    parser.add_argument("--free-end", action="store_true", help="let the path's last point move")
    parser.add_argument("--seed", type=int, default=0, help="training, validation and test needles")
    parser.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    parser.add_argument("--fast-cpu-loops", action="store_true",
                        help="XLA's one-kernel CPU loop (jneedle.use_fast_cpu_loops): faster small batches, "
                             "rounding differs in the last bits")
    parser.add_argument("--out", help=f"output folder; default {DEFAULT_OUT}-<scenario name>, numbered -2, -3, "
                        "... when it exists (an explicit --out that exists is refused unless --resume)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (or from step 0 when it has only "
                             "its config.json)")
    parser.add_argument("--checkpoint-every", type=int, default=5, help="steps between checkpoints")
    parser.add_argument("--print-every", type=int, default=1, help="steps between progress lines")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    args = parser.parse_args(argv)
    for name, minimum in INT_FLAGS.items():
        if getattr(args, name) < minimum:
            parser.error(f"--{name.replace('_', '-')} must be >= {minimum}, got {getattr(args, name)}")
    for name, (low, high, low_allowed, unit, why) in FLOAT_FLAGS.items():
        value = getattr(args, name)
        if not (math.isfinite(value) and (value >= low if low_allowed else value > low) and value <= high):
            parser.error(f"--{name.replace('_', '-')} must be finite and in {_range_text(low, high, low_allowed, unit)}"
                         f" ({why}), got {value:g}")
    if args.init == "straight" and args.tune == "gains":
        parser.error("--init straight plans a path: use --tune path or --tune both")
    if args.resume and not args.out:
        parser.error("--resume needs --out DIR (the folder of the run to continue)")
    return args


def fail(message: str) -> None:
    """One line ``optimize_gains: error: message`` on stderr, exit 2 (bad input; nothing is overwritten)."""
    print(f"optimize_gains: error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def safe_name(name: str) -> str:
    """``name`` as one harmless folder-name component: [A-Za-z0-9._-] kept, other runs as ``_``, no leading dot.

    A scenario named ``/../../escaped`` must not put the default folder outside ``runs/``.
    """
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).lstrip(".")[:MAX_NAME]
    return cleaned or "scenario"


def create_out(args, name: str, config: dict) -> str:
    """Creates the output folder and claims it by creating its config.json; returns its path.

    Atomic, so two runs started together never share a folder: ``os.mkdir``
    fails for the second (the default folder then takes the next number), and
    an explicit --out that exists empty is claimed by the exclusive creation
    of config.json. Exits 2 with one line when --out is taken or cannot be
    created (read-only, full disk); then whatever this call created is removed.
    """
    from jneedle import io

    out = args.out or f"{DEFAULT_OUT}-{safe_name(name)}"
    created = []
    try:
        if args.out:
            os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
            try:
                os.mkdir(out)
                created.append(out)
            except FileExistsError:
                if not os.path.isdir(out) or os.listdir(out):
                    fail(f"--out {out!r} exists and is not empty; refusing to overwrite it (pass --resume to "
                         f"continue that run, or choose another folder)")
        else:
            base = out
            os.makedirs(os.path.dirname(base), exist_ok=True)
            number = 1
            while True:
                out = base if number == 1 else f"{base}-{number}"
                try:
                    os.mkdir(out)
                    created.append(out)
                    break
                except FileExistsError:
                    number += 1
        config_file = os.path.join(out, "config.json")
        try:
            os.close(os.open(config_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            fail(f"--out {out!r} was just taken by another run; choose another folder")
        created.insert(0, config_file)
        io.write_json_atomic(config_file, config)
    except OSError as error:
        for path in created:  # only what this call made: an empty claim and an empty folder
            with contextlib.suppress(OSError):
                (os.rmdir if os.path.isdir(path) else os.unlink)(path)
        fail(f"cannot create the output folder {out!r} ({_reason(error)}); choose a writable --out")
    return out


def check_resume(out: str, fingerprint: str) -> bool:
    """Whether the run in ``out`` has a checkpoint to resume (True) or starts from step 0 (False).

    A folder with a config.json and no checkpoint.npz is a run stopped before
    its first checkpoint (killed during the first compile): it starts again
    from step 0 once its config.json is found to be this run's. Exits 2 with
    one line for anything else.
    """
    if not os.path.isdir(out):
        fail(f"--resume: --out {out!r} is not a folder")
    if os.path.exists(os.path.join(out, "checkpoint.npz")):
        return True
    config_file = os.path.join(out, "config.json")
    if not os.path.isfile(config_file):
        fail(f"--resume: {out!r} holds neither checkpoint.npz nor config.json; it is not a run folder")
    try:
        with open(config_file, "rb") as handle:
            raw = handle.read()
        data = json.loads(raw) if raw else None  # empty: claimed, killed before it was written
    except (OSError, ValueError) as error:
        fail(f"--resume: cannot read {config_file} ({_reason(error)}); start a new run instead")
    if data is not None:
        stored = data.get("fingerprint") if isinstance(data, dict) else None
        if stored is None and isinstance(data, dict):  # written before config.json kept its fingerprint
            stored = _fingerprint(data.get("scenario"), data.get("config"))
        if stored != fingerprint:
            fail(f"--resume: {config_file} was written by a run with another configuration (scenario, tuning "
                 f"choices, precision or seed); start a new run instead")
    return False


def _fingerprint(scenario_dict, config) -> str:
    return hashlib.sha256(json.dumps([scenario_dict, config], sort_keys=True).encode()).hexdigest()


def _reason(error: BaseException) -> str:
    return getattr(error, "strerror", None) or str(error) or type(error).__name__


class _WriteError(Exception):
    """A file of the run could not be written (the message names it and why)."""


@contextlib.contextmanager
def _writing(filename: str):
    """Turns an OSError of writing ``filename`` into a :class:`_WriteError` naming it."""
    try:
        yield
    except OSError as error:
        raise _WriteError(f"cannot write {filename} ({_reason(error)})") from None


def _hard_exit(code: int, message: str) -> None:
    """Exits at once (no cleanup that could wait on XLA), after ``message`` on stderr."""
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    os.write(2, f"\n{message}\n".encode())
    os._exit(code)


class Interrupts:
    """SIGINT and SIGTERM as a flag that the training loop reads between steps.

    Raising ``KeyboardInterrupt`` wherever the signal lands (inside XLA, in a
    garbage-collection callback) crashes or is swallowed; the handler only
    records the signal. During training the first signal lets the current step
    finish and be saved; a second exits at once. In the other phases there is
    nothing to finish and a signal exits at once. Messages go to stderr through
    ``os.write``: a handler may run while ``print`` is inside the same stream.

    Attributes:
        signum: the first signal received during training, or None.
        phase: ``"setup"``, ``"training"`` or ``"evaluation"``.
        out, checkpoint: the run's folder and checkpoint file (None until the folder is claimed).
        saved_step: the step of the checkpoint on disk (None: none yet).
    """

    def __init__(self, argv):
        self.argv = list(sys.argv[1:] if argv is None else argv)
        self.program = [sys.executable, sys.argv[0]] if argv is None else ["tuning/optimize_gains.py"]
        self.signum = None
        self.phase = "setup"
        self.out = self.checkpoint = self.saved_step = None

    @contextlib.contextmanager
    def installed(self):
        """Installs the handlers for the block (main thread only; the previous ones come back after)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {number: signal.signal(number, self._handle) for number in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for number, handler in previous.items():
                signal.signal(number, handler)

    def command(self) -> str:
        """The command that resumes (or starts again) this run: the same flags, --out, --resume."""
        words, skip = [], False
        for word in self.argv:
            if skip:
                skip = False
            elif word == "--out":
                skip = True
            elif word != "--resume" and not word.startswith("--out="):
                words.append(word)
        return shlex.join([*self.program, *words, "--out", self.out or "DIR", "--resume"])

    def on_disk(self) -> str:
        """What is on disk and the command that continues from it."""
        if self.out is None:
            return "nothing was written; start again with the same command"
        if self.saved_step is None:
            if os.path.exists(self.checkpoint):  # resuming, not loaded yet
                return f"the checkpoint {self.checkpoint} is untouched; resume with: {self.command()}"
            return f"no checkpoint was written ({self.out} has only config.json); start again with: {self.command()}"
        return (f"the last checkpoint on disk is from step {self.saved_step} ({self.checkpoint}); resume with: "
                f"{self.command()}")

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.phase == "training" and self.signum is None:
            self.signum = signum
            os.write(2, f"\noptimize_gains: {name} received: stopping after the current step, with a checkpoint "
                        f"(send {name} again to exit at once without one)\n".encode())
            return
        if self.signum is not None:
            _hard_exit(128 + signum, f"optimize_gains: second {name}: exiting at once, without saving; "
                                     f"{self.on_disk()}")
        where = ("before training" if self.phase == "setup" else
                 "during the held-out evaluation (training is done; resuming redoes the evaluation)")
        _hard_exit(128 + signum, f"optimize_gains: interrupted by {name} {where}; {self.on_disk()}")


_TERMS = (("tracking", "w_tracking"), ("target", "w_target"), ("clearance", "w_clearance_penalty"),
          ("reach", "w_reach"), ("alignment", "w_alignment_penalty"), ("effort", "w_effort"),
          ("saturation", "w_saturation"), ("curvature", "w_curvature"))


def progress_line(state, metrics, steps, elapsed, per_step, after_training=0.0, gains=("k1", "k2")) -> str:
    """One step's line; the ETA is the remaining steps at ``per_step`` s plus ``after_training`` s
    (the remaining validations and the held-out test, estimated from the validations so far);
    ``gains``: the names of the controller's parameters in ``metrics``."""
    eta = f"{(steps - state.step) * per_step + after_training:.0f} s" if per_step else "?"
    terms = " + ".join(f"{label} {metrics[key]:.3g}" for label, key in _TERMS if key in metrics)
    alpha = f" alpha {metrics['alpha']:.2f}" if "alpha" in metrics else ""
    return (f"step {state.step:4d}/{steps} loss {metrics['loss']:.4g} = {terms} | |grad| {metrics['grad_norm']:.2e}"
            f"{alpha} | clearance {metrics['clearance']:.2f} mm rmse {metrics['rmse']:.4f} mm "
            f"target err {metrics['target_error']:.4f} mm | at {' '.join(f'{g} {metrics[g]:.4g}' for g in gains)} | "
            f"{elapsed:.0f} s, ETA {eta}")


def validation_line(state, record) -> str:
    where = "untuned" if record["step"] < 0 else f"step {record['step']}"
    if record["feasible"]:
        status = f"objective {record['objective']:.5g}, completed {record['completed']:.0%}"
    else:
        status = f"infeasible ({record['reason'][:160]})"
    best = "untuned" if state.best_step < 0 else f"step {state.best_step}"
    return f"  validation {where}: {status} | best so far: {best} ({state.best_objective:.5g})"


def load_setup(args):
    """The scenario, uncertainty, weights, and whether a path was given (exits 2 on bad input)."""
    from jneedle import planning, scenario_file, scenarios, tuning

    built_in = scenarios.tuning_scenarios()
    if args.scenario in built_in:
        return built_in[args.scenario], tuning.Uncertainty(), tuning.LossWeights(), True
    if args.scenario.startswith("planning-"):
        reach = "6dof" if args.scenario.startswith("planning-6dof-") else "reduced"
        seed = args.scenario[len("planning-6dof-" if reach == "6dof" else "planning-"):]
        if not seed.isdigit():
            fail(f"--scenario {args.scenario!r}: planning-SEED (or planning-6dof-SEED) needs an integer seed >= 0")
        return (planning.planning_problem(int(seed), reach=reach).scenario, tuning.Uncertainty(),
                tuning.LossWeights(), True)
    try:
        setup = scenario_file.load_scenario(args.scenario)
    except scenario_file.ScenarioFileError as error:
        fail(str(error))
    return setup.scenario, setup.uncertainty, setup.weights, setup.path_given


#: Units of the numbers in result.json.
UNITS = {"target_error, rmse, max_abs_e_y, max_abs_e_z, clearance, margin, target_radius": "mm",
         "k1": "1/mm^2", "k2": "1/mm", "lookahead": "mm", "tolerance": "rad", "gain": "1/mm",
         "heading_gain": "fraction in (0, 1)", "objective, loss and its terms": "dimensionless (weighted)",
         "*_rate, success, reached, collided, margin_violated, saturated_fraction": "fraction in [0, 1]",
         "timing_s": "s", "path control points": "mm"}


def main(argv=None) -> int:
    args = parse_args(argv)
    interrupts = Interrupts(argv)
    with interrupts.installed():
        try:
            return _run(args, interrupts)
        except _WriteError as error:
            print(f"optimize_gains: error: {error}; {interrupts.on_disk()}", file=sys.stderr, flush=True)
            return 1


def _run(args, interrupts: Interrupts) -> int:
    if args.fast_cpu_loops:
        from jneedle import xla_flags

        # Before the first computation (a main called from a running session: too late, said in the log).
        args.fast_cpu_loops = xla_flags.use_fast_cpu_loops(strict=False)
    import jax

    jax.config.update("jax_enable_x64", bool(args.x64))
    from jneedle import checkpoints, estimators, io, scenario_file, tuning

    started = time.perf_counter()
    scenario, uncertainty, weights, path_given = load_setup(args)
    if args.init is None:
        args.init = "path" if path_given else "straight"
    if args.init == "straight" and args.tune == "gains":
        fail(f"{args.scenario}: a scenario without a path needs a planned one: use --tune path or --tune both")
    try:
        problem, params0 = tuning.problem_from_scenario(
            scenario, uncertainty=uncertainty, weights=weights, tune=args.tune, batch=args.batch,
            degree=args.degree, fix_end=not args.free_end, damping=args.damping, truncate_gradient=args.truncate,
            init=args.init, sigma_gains=args.sigma_gains, sigma_path=args.sigma_path, controller=args.controller)
    except ValueError as error:
        fail(f"--scenario {args.scenario}: {error}")
    estimator = None if args.estimator == "random_search" else estimators.estimator_from_name(args.estimator,
                                                                                              args.pairs)
    scenario_dict = scenario_file.scenario_to_dict(scenario, uncertainty, weights)
    config = {name: getattr(args, name) for name in (
        "tune", "init", "estimator", "pairs", "batch", "val_batch", "validate_every", "test_batch", "lr", "lr_path",
        "clip", "sigma_gains", "sigma_path", "truncate", "damping", "degree", "free_end", "seed", "x64")}
    if args.controller != "fl":  # FL runs keep the fingerprint of runs made before --controller (resumable)
        config["controller"] = args.controller
    fingerprint = _fingerprint(scenario_dict, config)
    config_record = {"fingerprint": fingerprint, "config": config, "scenario": scenario_dict}
    optimizer = tuning.make_optimizer(args.tune, lr_gains=args.lr, lr_path=args.lr_path, clip=args.clip)

    if args.resume:
        out = args.out
        has_checkpoint = check_resume(out, fingerprint)
    else:
        out, has_checkpoint = create_out(args, scenario.name, config_record), False
    checkpoint_file = os.path.join(out, "checkpoint.npz")
    interrupts.out, interrupts.checkpoint = out, checkpoint_file
    last_saved = [None]
    state = None
    if has_checkpoint:
        try:
            state = checkpoints.load_checkpoint(checkpoint_file, params0, optimizer.init(params0), fingerprint)
        except checkpoints.CheckpointError as error:
            fail(str(error))
        if state.step > args.steps:
            fail(f"--steps {args.steps} is fewer than the {state.step} steps the checkpoint {checkpoint_file} "
                 f"has done; pass --steps {state.step} (to redo the evaluation) or more")
        last_saved[0], interrupts.saved_step = state, state.step
        for name in os.listdir(out):  # temporary files of writes cut short by a kill
            if name.startswith(".") and name.endswith(".tmp"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(out, name))
    elif args.resume:
        with open(os.path.join(out, "config.json"), "rb") as handle:
            empty = not handle.read(1)
        if empty:  # claimed by a run killed before it wrote its config
            with _writing(os.path.join(out, "config.json")):
                io.write_json_atomic(os.path.join(out, "config.json"), config_record)

    per_step_rollouts = (args.pairs + 1) * args.batch if estimator is None else estimator.rollouts(args.batch)
    print(f"jneedle tuning: scenario {scenario.name!r}, controller {args.controller}, tune {args.tune} "
          f"(init {args.init}), estimator "
          f"{args.estimator}, {args.steps} steps x {per_step_rollouts} rollouts x {scenario.num_steps} control "
          f"periods, validation {args.val_batch} needles every {args.validate_every} steps, test "
          f"{args.test_batch} needles, {'float64' if args.x64 else 'float32'}, out {out}"
          + (f", fast CPU loops: {args.fast_cpu_loops}" if args.fast_cpu_loops else ""), flush=True)

    def save(state):
        if state is last_saved[0]:  # already on disk (a finished run resumed only to redo its evaluation)
            return
        with _writing(checkpoint_file):
            checkpoints.save_checkpoint(checkpoint_file, state, fingerprint)
        last_saved[0], interrupts.saved_step = state, state.step

    train_key, validation_key, test_key = jax.random.split(jax.random.key(args.seed), 3)
    validation_needles = tuning.sample_conditions(validation_key, scenario, uncertainty, args.val_batch)
    if state is not None:
        print(f"resuming from step {state.step}" if state.step < args.steps else
              f"the checkpoint has done all {state.step} steps: redoing the held-out evaluation", flush=True)
    else:
        if args.resume:
            print(f"no checkpoint in {out} yet (its config.json matches): starting the run from step 0", flush=True)
        print("validating the untuned scenario (compiling the validation rollout) ...", flush=True)
        state = tuning.initial_state(problem, params0, optimizer.init(params0), validation_needles)
        save(state)  # resumable from here on
        print(validation_line(state, state.validation[0]), flush=True)
    if estimator is None:
        update = tuning.make_random_search_update(problem, args.pairs)
    else:
        update = tuning.make_update(problem, optimizer, estimator)

    gain_names = tuple(parameter.name for parameter in problem.tunable.parameters)
    timing = {"first_step_s": None}
    last = [time.perf_counter()]
    per_step = [0.0]
    validation_s = [None]  # seconds of one validation (running mean), for the ETA

    def report(state, metrics):
        now = time.perf_counter()
        duration, last[0] = now - last[0], now
        if timing["first_step_s"] is None:
            timing["first_step_s"] = duration  # compile + one step
        else:
            per_step[0] = duration if per_step[0] == 0 else 0.8 * per_step[0] + 0.2 * duration
        if state.step % args.print_every == 0 or state.step == args.steps:
            print(progress_line(state, metrics, args.steps, now - started, per_step[0],
                                after_training(state.step), gain_names), flush=True)

    def after_training(step):
        """Seconds still to come besides the steps: validations, and the test (two setups, test_batch needles)."""
        if validation_s[0] is None:
            return 0.0
        every = args.validate_every  # validations at multiples of every, and after the last step
        remaining = args.steps // every - step // every + (args.steps % every != 0)
        return validation_s[0] * (remaining + 2 * args.test_batch / args.val_batch)

    def report_validation(state, record):
        now = time.perf_counter()
        if state.step > 0:  # the first validations include their compilation
            duration = now - last[0]
            validation_s[0] = duration if validation_s[0] is None else 0.8 * validation_s[0] + 0.2 * duration
        print(validation_line(state, record), flush=True)
        last[0] = time.perf_counter()

    def report_test(label, seconds):
        print(f"  tested {label} on {args.test_batch} needles in {seconds:.0f} s", flush=True)

    def partial_result(state, selection, **extra):
        """result.json of a run that returns nothing: why, its validations and losses."""
        with _writing(os.path.join(out, "result.json")):
            io.write_json_atomic(os.path.join(out, "result.json"), {
                "units": UNITS, "scenario": scenario_dict, "config": dict(config, steps=args.steps), **extra,
                "selection": dict(selection, validation=list(state.validation)),
                "loss_history": list(state.history)})

    if args.steps > state.step:
        print(f"compiling the {args.estimator} update (the first step includes it) ...", flush=True)
    train_started = time.perf_counter()
    interrupts.phase = "training"
    try:
        state = tuning.optimize(update, state, steps=args.steps, key=train_key,
                                validate_fn=tuning.validation_fn(problem, validation_needles),
                                validate_every=args.validate_every, callback=report,
                                validation_callback=report_validation, checkpoint_every=args.checkpoint_every,
                                save=save, should_stop=lambda: interrupts.signum is not None)
    except tuning.NonFiniteStep as stop:
        interrupts.phase = "evaluation"
        partial_result(stop.state, {"selected": None, "reason": f"stopped at step {stop.step}: {stop.reason}"},
                       stopped={"step": stop.step, "reason": stop.reason, "last_good_step": stop.state.step,
                                "checkpoint": checkpoint_file})
        print(f"optimize_gains: stopped at step {stop.step}: {stop.reason}; the last good checkpoint (step "
              f"{interrupts.saved_step}) is kept in {checkpoint_file}; result.json says why (a smaller --lr, "
              f"--lr-path or --clip may help)", file=sys.stderr, flush=True)
        return 1
    interrupts.phase = "evaluation"
    if interrupts.signum is not None:
        print(f"\noptimize_gains: interrupted after step {state.step} ({signal.Signals(interrupts.signum).name}); "
              f"checkpoint saved to {checkpoint_file}; resume with: {interrupts.command()}", file=sys.stderr,
              flush=True)
        return 128 + interrupts.signum
    train_seconds = time.perf_counter() - train_started

    # Held-out test: the same needles for both setups, none used for training or selection.
    try:
        selected = tuning.selected_setup(problem, state)
    except tuning.NoFeasibleCandidate as error:
        partial_result(state, {"selected": None, "reason": str(error)})
        print(f"optimize_gains: {error}; nothing returned (result.json says why)", file=sys.stderr)
        return 3
    print(f"selected: {selected.label} (validation objective {state.best_objective:.5g}, untuned "
          f"{state.validation[0]['objective']:.5g}); testing both on {args.test_batch} held-out needles ...",
          flush=True)
    keep = 0 if args.no_plots else max(1, scenario.num_steps // 2000)  # rows kept for the figures
    test = tuning.held_out_test(problem, state, test_key, args.test_batch, keep, progress=report_test)
    untuned, comparison = tuning.untuned_setup(problem), test["comparison"]
    # A scenario file holds FL's gains; another law's tuned parameters are in result.json's "parameters".
    fl_gains = selected.gains if args.controller == "fl" else {}
    tuned_scenario = scenario_file.scenario_to_dict(
        dataclasses.replace(scenario, name=f"{scenario.name}-tuned", path=selected.path, **fl_gains),
        uncertainty, weights)
    law = problem.tunable.description
    result = {
        "units": UNITS,
        "scenario": scenario_dict,
        "config": dict(config, steps=args.steps),
        "parameters": {"controller": args.controller, "untuned": _describe(untuned),
                       "tuned": dict(_describe(selected), selected=selected.label)},
        "selection": {"selected_step": state.best_step, "selected": selected.label,
                      "validation_objective": {"untuned": state.validation[0]["objective"],
                                               "tuned": state.best_objective},
                      "validation_needles": args.val_batch, "validation": list(state.validation)},
        "test": {"needles": args.test_batch,
                 "untuned": dict(test["summary"]["untuned"], controller=f"the scenario's path, untuned: {law}"),
                 "tuned": dict(test["summary"]["tuned"], controller=f"the selected path and parameters: {law}"),
                 "comparison": comparison,
                 "verdicts": {name: entry["verdict"] for name, entry in comparison.items()}},
        "loss_history": list(state.history),
        "timing_s": {"total": time.perf_counter() - started, "training": train_seconds,
                     "first_step_with_compile": timing["first_step_s"], "per_step": per_step[0]},
    }
    for name, data in (("result.json", result), ("tuned_scenario.json", tuned_scenario)):
        with _writing(os.path.join(out, name)):
            io.write_json_atomic(os.path.join(out, name), data)
    if not args.no_plots:
        print("plotting ...", flush=True)
        _plots(out, scenario, untuned, selected, state, test["trajectories"]["untuned"],
               test["trajectories"]["tuned"], test["summary"], float(weights.margin))
    print(f"\nheld-out test batch of {args.test_batch} needles (mm), {law}:")
    print(f"{'':9s} {'objective':>10s} {'worst clear':>11s} {'margin violated':>15s} {'mean target':>11s} "
          f"{'worst target':>12s} {'mean RMSE':>9s} {'reached':>8s} {'collided':>8s} {'success':>8s}")
    for label, summary in (("untuned", result["test"]["untuned"]), ("tuned", result["test"]["tuned"])):
        print(f"{label:9s} {summary['objective_mean']:10.4g} {summary['clearance_min']:11.3f} "
              f"{summary['margin_violated_rate']:15.1%} {summary['target_error_mean']:11.4f} "
              f"{summary['target_error_worst']:12.4f} {summary['rmse_mean']:9.4f} {summary['reached_rate']:8.1%} "
              f"{summary['collided_rate']:8.1%} {summary['success_rate']:8.1%}")
    print("tuned - untuned, paired 95 % bootstrap interval:")
    for name, entry in comparison.items():
        print(f"  {name:16s} {entry['difference']:+.4g} [{entry['low']:+.4g}, {entry['high']:+.4g}] "
              f"({entry['better']} is better): {entry['verdict']}")
    print(f"selected {selected.label}: {selected.describe(problem)}; wrote "
          f"{out}/result.json and {out}/tuned_scenario.json in {result['timing_s']['total']:.0f} s")
    return 0


def _describe(setup) -> dict:
    from jneedle import scenario_file

    return dict(setup.gains, path=scenario_file.path_to_dict(setup.path))


#: The test summary's numbers printed on paths.png, per setup.
_FIGURE_NUMBERS = ("objective_mean", "rmse_mean", "target_error_mean", "target_error_worst", "clearance_min",
                   "success_rate", "margin_violated_rate", "collided_rate")


def _plots(out, scenario, untuned, selected, state, before_trajectories, after_trajectories, summaries, margin,
           shown=32) -> None:
    """paths.png (every test needle in the distance bands, ``shown`` of them drawn) and loss.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jneedle import io, plotting

    labels = ("untuned", f"tuned ({selected.label})")
    numbers = {label: dict(setup.gains, **{key: summary[key] for key in _FIGURE_NUMBERS})
               for label, setup, summary in zip(labels, (untuned, selected),
                                                 (summaries["untuned"], summaries["tuned"]))}
    needles = summaries["untuned"]["needles"]
    figures = {
        "paths.png": plotting.plot_tuning(
            [(labels[0], untuned.path, before_trajectories), (labels[1], selected.path, after_trajectories)],
            obstacles=scenario.obstacles, target=scenario.target, margin=margin, numbers=numbers,
            max_needles=shown, title=f"{scenario.name}: {needles} held-out test needles ({min(shown, needles)} "
                                     f"drawn) before and after tuning"),
        "loss.png": plotting.plot_loss_history(state.history, validation=state.validation,
                                               title="training loss and its weighted terms"),
    }
    for name, figure in figures.items():
        import io as _io

        buffer = _io.BytesIO()
        figure.savefig(buffer, format="png", dpi=110)
        plt.close(figure)
        with _writing(os.path.join(out, name)):
            io.write_bytes_atomic(os.path.join(out, name), buffer.getvalue())


if __name__ == "__main__":
    sys.exit(main())
