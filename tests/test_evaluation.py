"""Per-needle outcomes (success means success), paired bootstrap intervals and verdicts."""

import jax.numpy as jnp
import numpy as np
import pytest

import jneedle
from jneedle import evaluation


def _trajectories(tips, status):
    """A batch of straight trajectories ending at `tips` (B, 3), from x = 0, with the given statuses."""
    tips = np.asarray(tips, dtype=float)
    rows = 101  # a row every 1 mm in x for a tip at x = 100
    fractions = np.linspace(0, 1, rows)[None, :, None]
    positions = fractions * tips[:, None, :]
    batch = tips.shape[0]
    state = np.concatenate([positions, np.zeros((batch, rows, 2))], axis=2)
    zeros = jnp.zeros((batch, rows))
    return jneedle.Trajectory(time=zeros, state=jnp.asarray(state), state_estimate=jnp.asarray(state), omega=zeros,
                              omega_raw=zeros, u=zeros, s=zeros, dn=zeros, db=zeros, distance=zeros, z2=zeros,
                              z3=zeros, u1=zeros, u2=zeros, a11=zeros, a12=zeros, alignment=zeros + 1,
                              active=jnp.ones((batch, rows), bool), status=jnp.asarray(status))


def test_success_needs_the_target_no_collision_and_the_margin():
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=100.0)
    # A sphere whose surface is 1.5 mm from the shaft y = z = 0 at x = 50.
    sphere = jneedle.Sphere(center=jnp.array([50.0, 4.5, 0.0]), radius=3.0)
    tips = [[100, 0, 0],      # clearance 1.5 mm >= margin 1 mm, on target: success
            [100, 6, 0],      # its shaft passes through the sphere: collided (and 6 mm off the target)
            [100, 0, 0.3],    # target error 0.3 mm <= 0.5 mm: success
            [100, 0, 0.8],    # target error 0.8 mm > 0.5 mm: not reached
            [100, 0, 0]]      # status left_tube: not reached
    status = [1, 1, 1, 1, 2]
    result = evaluation.batch_outcomes(line, _trajectories(tips, status), target=jnp.array([100.0, 0, 0]),
                                 obstacles=(sphere,), omega_max=10.0, margin=1.0, target_radius=0.5)
    np.testing.assert_array_equal(result.reached, [1, 0, 1, 0, 0])  # the collided tip ends 6 mm off the target
    np.testing.assert_array_equal(result.collided, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(result.success, [1, 0, 1, 0, 0])
    np.testing.assert_allclose(result.clearance[0], 1.5, atol=1e-9)
    # The same batch with a 2 mm margin: the 1.5 mm passes now violate it and are no success.
    strict = evaluation.batch_outcomes(line, _trajectories(tips, status), target=jnp.array([100.0, 0, 0]),
                                 obstacles=(sphere,), omega_max=10.0, margin=2.0)
    assert strict.margin_violated[0] == 1 and strict.success[0] == 0
    summary = evaluation.summarize(strict)
    assert summary["collided_rate"] == pytest.approx(0.2) and summary["statuses"] == {"reached_end": 4,
                                                                                        "left_tube": 1}


def test_a_collided_needle_at_the_target_is_no_success():
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=100.0)
    sphere = jneedle.Sphere(center=jnp.array([50.0, 0.5, 0.0]), radius=1.0)  # cuts the path
    result = evaluation.batch_outcomes(line, _trajectories([[100, 0, 0]] * 2, [1, 1]), target=jnp.array([100.0, 0, 0]),
                                 obstacles=(sphere,), omega_max=10.0, margin=2.0)
    assert result.reached.tolist() == [1, 1] and result.collided.tolist() == [1, 1]
    assert result.success.tolist() == [0, 0]


def test_a_nan_needle_is_a_failure_not_a_success():
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=100.0)
    sphere = jneedle.Sphere(center=jnp.array([50.0, 10.0, 0.0]), radius=1.0)
    result = evaluation.batch_outcomes(line, _trajectories([[100, 0, 0], [np.nan, 0, 0]], [1, 4]),
                                 target=jnp.array([100.0, 0, 0]), obstacles=(sphere,), omega_max=10.0, margin=2.0)
    assert result.success.tolist() == [1, 0] and result.collided.tolist() == [0, 1]


def test_paired_bootstrap_covers_the_true_difference(rng):
    """Over 200 synthetic paired experiments the 95 % interval covers the true mean difference ~95 % of the time."""
    covered = 0
    for trial in range(200):
        before = rng.normal(1.0, 0.3, 256)
        after = before - 0.02 + rng.normal(0, 0.1, 256)  # true mean difference -0.02
        interval = evaluation.paired_bootstrap(before, after, num_resamples=1000, seed=trial)
        covered += interval["low"] <= -0.02 <= interval["high"]
        assert interval["low"] <= interval["difference"] <= interval["high"]
    assert 0.90 <= covered / 200 <= 0.99


def test_verdicts_read_the_interval_with_its_direction():
    better = {"low": -0.3, "high": -0.1}
    assert evaluation.verdict(better, "lower") == "improved"
    assert evaluation.verdict(better, "higher") == "worse"
    assert evaluation.verdict({"low": -0.1, "high": 0.2}, "lower") == "no significant change"
    assert evaluation.verdict({"low": 0.0, "high": 0.0}, "higher") == "no significant change"
    with pytest.raises(ValueError, match="`better`"):
        evaluation.verdict(better, "smaller")


def test_paired_bootstrap_rejects_unpaired_or_non_finite_samples():
    with pytest.raises(ValueError, match="same shape"):
        evaluation.paired_bootstrap(np.zeros(5), np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        evaluation.paired_bootstrap(np.array([1.0, np.nan]), np.zeros(2))
    with pytest.raises(ValueError, match="`level`"):
        evaluation.paired_bootstrap(np.zeros(4), np.ones(4), level=1.5)


def test_compare_pairs_every_metric_and_says_worse_when_worse(rng):
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=100.0)
    tips_good = np.column_stack([np.full(64, 100.0), rng.normal(0, 0.05, 64), np.zeros(64)])
    tips_bad = tips_good + [0, 0.4, 0]
    common = dict(target=jnp.array([100.0, 0, 0]), obstacles=(), omega_max=10.0, margin=2.0)
    good = evaluation.batch_outcomes(line, _trajectories(tips_good, [1] * 64), **common)
    bad = evaluation.batch_outcomes(line, _trajectories(tips_bad, [1] * 64), **common)
    comparison = evaluation.compare(good, bad)
    assert comparison["target_error"]["verdict"] == "worse"
    assert evaluation.compare(bad, good)["target_error"]["verdict"] == "improved"
    assert comparison["collided"]["verdict"] == "no significant change"
    with pytest.raises(ValueError, match="same needles"):
        evaluation.compare(good, evaluation.batch_outcomes(line, _trajectories(tips_good[:10], [1] * 10), **common))


def test_a_setup_that_turns_needles_nan_is_worse_whatever_the_finite_ones_say():
    line = jneedle.Line(start=[0.0, 0, 0], direction=[1.0, 0, 0], length=100.0)
    common = dict(target=jnp.array([100.0, 0, 0]), obstacles=(), omega_max=10.0, margin=2.0)
    tips = np.column_stack([np.full(8, 100.0), np.linspace(0.1, 0.4, 8), np.zeros(8)])
    before = evaluation.batch_outcomes(line, _trajectories(tips, [1] * 8), **common)
    better_but_nan = tips * [1, 0.5, 1]
    better_but_nan[3] = np.nan
    after = evaluation.batch_outcomes(line, _trajectories(better_but_nan, [1, 1, 1, 4, 1, 1, 1, 1]), **common)
    comparison = evaluation.compare(before, after)
    assert comparison["target_error"]["verdict"] == "worse"
    assert comparison["target_error"]["nonfinite_after"] == 1 and comparison["target_error"]["needles"] == 7
    assert comparison["target_error"]["difference"] < 0  # the finite needles did improve
