"""Bad input to the library's entry points: a clear ValueError before any tracing, naming the field.

Scenario files have their own cases (test_scenario_file.py), as do the path
constructors (test_paths.py), the model (test_model.py), the controller
(test_control.py) and the rollout's arguments (test_simulate.py); these are the
cases that involve several inputs at once: the start against the path, the
scenario's fields against each other, and the precision rule.
"""

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import control, frenet, obstacles, paths, scenarios

NAN, INF = float("nan"), float("inf")
LINE = paths.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=50.0)
ARC = paths.Arc(start=[0.0, 0, 0], tangent=[1.0, 0, 0], bend=[0.0, 1, 0], radius=40.0, length=60.0)
CONTROLLER = jneedle.FLController(k1=25.0, k2=10.0, kappa_hat=0.0022)
GOOD = jnp.array([0.0, 0.1, 0.0, 0.0, 0.05])


def _simulate(path=LINE, q0=GOOD, controller=CONTROLLER, **kwargs):
    arguments = dict(kappa=0.002, num_steps=5)
    arguments.update(kwargs)
    return jneedle.simulate(path, q0, controller, **arguments)


def _batch(q0, **kwargs):
    return jneedle.simulate_batch(LINE, q0, CONTROLLER, kappa=0.002, num_steps=5, **kwargs)


ROLLOUT_CASES = [
    ("theta0 = 0", lambda: _simulate(q0=GOOD.at[4].set(0.0)), "sin(theta) = 0"),
    ("theta0 = pi", lambda: _simulate(q0=GOOD.at[4].set(math.pi)), "small positive value"),
    ("theta0_hat = 0", lambda: _simulate(theta0_hat=0.0), "`theta0_hat`"),
    ("batched theta0 = 0", lambda: _batch(jnp.stack([GOOD, GOOD.at[4].set(0.0)])), "sin(theta) = 0"),
    ("tip behind the start", lambda: _simulate(q0=GOOD.at[0].set(-3.0)), "3 mm behind the path's start"),
    ("one batch row behind", lambda: _batch(jnp.stack([GOOD, GOOD.at[0].set(-2.0)])), "(row 1) starts 2 mm behind"),
    ("outside the tube", lambda: _simulate(path=ARC, q0=jnp.array([0.0, 80.0, 0.0, 0.0, 0.05])),
     "outside the valid tube"),
    ("NaN in the state", lambda: _simulate(q0=GOOD.at[1].set(NAN)), "`q0` must be finite"),
    ("inf in the state", lambda: _simulate(q0=GOOD.at[3].set(INF)), "`q0` must be finite"),
    ("state of 4", lambda: _simulate(q0=GOOD[:4]), "`q0` must have shape (5,)"),
    ("batch where one is expected", lambda: _simulate(q0=jnp.stack([GOOD, GOOD])), "`q0` must have shape (5,)"),
    ("one where a batch is expected", lambda: _batch(GOOD), "`q0` must have shape (B, 5)"),
    ("NaN curvature", lambda: _simulate(kappa=NAN), "`kappa` must be finite and > 0"),
    ("zero curvature", lambda: _simulate(kappa=0.0), "`kappa` must be finite and > 0"),
    ("negative speed", lambda: _simulate(v=-1.0), "`v` must be finite and > 0"),
    ("inf speed", lambda: _simulate(v=INF), "`v` must be finite and > 0"),
    ("zero dt", lambda: _simulate(dt=0.0), "`dt` must be finite and > 0"),
    ("zero steps", lambda: _simulate(num_steps=0), "`num_steps` must be an int >= 1"),
    ("fractional steps", lambda: _simulate(num_steps=2.5), "`num_steps` must be an int >= 1"),
    ("zero k1", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, k1=0.0)), "`k1` must be finite and > 0"),
    ("negative k2", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, k2=-1.0)), "`k2` must be"),
    ("NaN gain", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, k1=NAN)), "`k1` must be finite"),
    ("zero omega_max", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, omega_max=0.0)),
     "`omega_max` must be finite and > 0"),
    ("inf kappa_hat", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, kappa_hat=INF)), "`kappa_hat`"),
    ("NaN in a path", lambda: _simulate(path=paths.Line(start=[0.0, NAN, 0], direction=[1.0, 0, 0], length=5.0)),
     "`start` must be finite"),
    ("zero-length path", lambda: _simulate(path=paths.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=0.0)),
     "`length` must be finite and > 0"),
    ("zero direction", lambda: _simulate(path=paths.Line(start=[0.0, 0, 0], direction=[0.0, 0, 0], length=5.0)),
     "`direction` must be a nonzero vector"),
    ("helix without curvature", lambda: paths.Helix([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], 0.0, 0.05, 5.0).check(),
     "`curvature` must be finite and > 0"),
    ("Bezier of one point", lambda: paths.Bezier([[0.0, 0, 0]]), "`control_points` must have shape (n + 1, 3)"),
    ("Bezier with a repeated last point",
     lambda: paths.Bezier([[0.0, 0, 0], [1.0, 0, 0], [2.0, 1, 0], [2.0, 1, 0]]).check(), "zero speed"),
    ("Bezier folded back", lambda: paths.Bezier([[0.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0]]).check(), "zero speed"),
    ("Bezier with a NaN", lambda: paths.Bezier([[0.0, 0, 0], [1.0, NAN, 0], [2.0, 0, 0]]).check(), "must be finite"),
    ("NaN obstacle", lambda: obstacles.Sphere(jnp.array([1.0, NAN, 0.0]), 1.0).check(), "`center` must be finite"),
    ("inf obstacle radius", lambda: obstacles.Sphere(jnp.array([1.0, 0.0, 0.0]), INF).check(), "`radius`"),
    ("cylinder of zero length", lambda: obstacles.Cylinder(jnp.zeros(3), jnp.array([0.0, 0, 1]), 1.0, 0.0).check(),
     "`length` must be > 0"),
    ("controller with a bad choice", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, saturation="soft")),
     "`saturation` must be one of"),
    ("negative damping", lambda: _simulate(controller=dataclasses.replace(CONTROLLER, damping=-0.1)),
     "`damping` must be finite and >= 0"),
    ("project a batch", lambda: frenet.project(LINE, jnp.zeros((2, 3))), "`p` must have shape (3,)"),
    ("path_errors of a batch", lambda: frenet.path_errors(LINE, jnp.zeros((2, 5))), "`q` must have shape (5,)"),
    ("chained form of a bad choice",
     lambda: control.chained_form(LINE, GOOD, 0.0, kappa_hat=0.0022, v=1.0, lie_derivatives="symbolic"),
     "`lie_derivatives` must be one of"),
]


@pytest.mark.parametrize("make, message", [case[1:] for case in ROLLOUT_CASES], ids=[case[0] for case in ROLLOUT_CASES])
def test_bad_input_is_rejected_before_tracing(make, message):
    with pytest.raises(ValueError) as info:
        make()
    assert message in str(info.value), str(info.value)


def test_starts_within_the_tolerances_are_accepted():
    # Slightly behind the start (a lateral offset on a slanted path), near the tube's edge.
    assert int(_simulate(q0=GOOD.at[0].set(-0.9)).status) in (0, 1)
    near_edge = jnp.array([0.0, 30.0, 0.0, 0.0, 0.05])  # 30 mm toward the centre of a 40 mm arc
    _simulate(path=ARC, q0=near_edge)


def _obstacle_scenario(**changes):
    return dataclasses.replace(scenarios.obstacle(), **changes)


SCENARIO_CASES = [
    ("obstacle on the entry", dict(obstacles=(obstacles.Sphere(jnp.array([1.0, 0.0, 0.0]), 2.0),)),
     "`obstacles[0]`: contains the entry point"),
    ("obstacle on the target", dict(obstacles=(obstacles.Sphere(jnp.array([139.0, 0.0, 0.0]), 2.0),)),
     "`obstacles[0]`: contains the target"),
    ("unreachable depth", dict(target_depth=900.0), "`target_depth`: 900 mm is beyond"),
    ("target off the path", dict(target=jnp.array([140.0, -5.0, 0.0])),
     "`target`: [140.0, -5.0, 0.0] is 5 mm from the path (closest point [140.0, 0.0, 0.0])"),
    ("depth before the entry", dict(target_depth=-1.0), "`target_depth`: must be beyond the entry depth"),
    ("theta0 = 0", dict(q0=jnp.zeros(5)), "`q0[4]`: theta0 = 0"),
    ("NaN start", dict(q0=jnp.array([0.0, NAN, 0, 0, 0.5])), "`q0`: must be 5 finite numbers"),
    ("zero speed", dict(v=0.0), "`v`: must be finite and > 0"),
    ("NaN gain", dict(k2=NAN), "`k2`: must be finite and > 0"),
    ("target of 2", dict(target=jnp.zeros(2)), "`target`: must be 3 finite numbers"),
    ("bad obstacle", dict(obstacles=(obstacles.Sphere(jnp.array([70.0, 0.0, 0.0]), -5.0),)),
     "`obstacles[0]`: Sphere: `radius`"),
]


@pytest.mark.parametrize("changes, message", [case[1:] for case in SCENARIO_CASES],
                         ids=[case[0] for case in SCENARIO_CASES])
def test_bad_scenarios_are_rejected(changes, message):
    with pytest.raises(scenarios.ScenarioError) as info:
        _obstacle_scenario(**changes).check()
    assert message in str(info.value), str(info.value)


def test_the_paper_scenarios_pass_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for scenario in scenarios.paper_scenarios().values():
            assert scenario.check() is scenario


def test_turning_beyond_the_needle_is_reported_where_and_why():
    """sin(theta) - kappa x is constant: a path steeper than theta(x) = asin(sin theta0 + kappa x) cannot be followed."""
    kappa, theta0 = 0.002, 0.1
    # A planar arc that turns away from the x axis (its angle grows as s / R) faster than the needle (kappa = 1/500).
    arc = paths.Arc(start=[0.0, 0, 0], tangent=[math.cos(theta0), math.sin(theta0), 0], bend=[-1.0, 1.0, 0],
                    radius=200.0, length=100.0)
    limit = scenarios.turning_limit(arc, [0, 0, 0, 0, theta0], kappa)
    assert limit is not None
    # Independent: the arc's angle is theta0 + s / R at depth x(s) = R (sin(theta0 + s/R) - sin(theta0)); the
    # needle's is asin(sin(theta0) + kappa x), which grows at kappa cos(theta0) / cos(theta) ~ 0.002 /mm < 1/R.
    s = limit.u
    np.testing.assert_allclose(limit.path_angle, theta0 + s / 200.0, atol=1e-9)
    np.testing.assert_allclose(limit.depth, 200.0 * (math.sin(theta0 + s / 200.0) - math.sin(theta0)), atol=1e-9)
    assert limit.path_angle > limit.needle_angle and s < 1.0  # from the start
    # Bending toward the axis is fine until the angle on the other side outgrows the needle's
    # (|theta0 - s / R| > theta(x) past s ~ 67 mm), and so are the paper's paths.
    gentle = dataclasses.replace(arc, bend=jnp.array([1.0, -1.0, 0.0]), length=jnp.asarray(60.0))
    assert scenarios.turning_limit(gentle, [0, 0, 0, 0, theta0], kappa) is None
    scenario = dataclasses.replace(scenarios.helix(), path=arc, q0=jnp.array([0, 0, 0, 0, theta0]),
                                   target=arc.point(arc.length), target_depth=90.0)
    with pytest.warns(UserWarning, match=r"cannot be followed from depth x = .*sin\(theta\) - kappa x is constant"):
        scenario.check()


@pytest.mark.slow  # > 3.4 s on 2 cores: not in the quick subset
@pytest.mark.parametrize("state_dtype", [jnp.float32, jnp.float64])
def test_the_state_sets_the_precision(state_dtype):
    """One rule: float leaves of paths, controllers and scalars follow the state's (or point's) dtype."""
    other = jnp.float64 if state_dtype == jnp.float32 else jnp.float32
    path = paths.Arc(start=jnp.zeros(3, other), tangent=jnp.array([1.0, 0, 0], other),
                     bend=jnp.array([0.0, 1, 0], other), radius=jnp.asarray(300.0, other),
                     length=jnp.asarray(40.0, other))
    controller = jneedle.FLController(k1=jnp.asarray(25.0, other), k2=10.0, kappa_hat=0.0022)
    q = jnp.array([0.0, 0.2, 0.1, 0.0, 0.05], state_dtype)
    trajectory = jneedle.simulate(path, q, controller, kappa=jnp.asarray(0.002, other), num_steps=20)
    for name in ("state", "omega", "u", "s", "dn", "a11", "time"):
        assert getattr(trajectory, name).dtype == state_dtype, name
    u = frenet.project(path, q[:3])
    assert u.dtype == state_dtype
    assert frenet.path_errors(path, q).dn.dtype == state_dtype
    assert frenet.frame(path, u).normal.dtype == state_dtype
    assert control.fl_omega(path, q, u, controller, 1.0).omega.dtype == state_dtype
    # An integer state is the default float.
    assert frenet.path_errors(path, jnp.array([0, 0, 0, 0, 1])).dn.dtype == jnp.result_type(float)
