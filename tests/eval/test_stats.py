"""Intervals and verdicts against independent computations: scipy's bootstrap, exact enumeration
of the crossed bootstrap distribution, the verdict table written out by hand, and the seed
projection against generating variances and repeated simulated experiments."""

import itertools

import numpy as np
import pytest
import scipy.stats

from vtjax.eval import stats


def made_up(seeds, trials, seed=0, shift=0.0):
    rng = np.random.default_rng(seed)
    trial_effect = rng.normal(0.05, 0.01, trials)
    seed_effect = rng.normal(0.0, 0.003, (seeds, 1))
    return trial_effect + seed_effect + shift + rng.normal(0, 0.002, (seeds, trials))


def test_one_seed_interval_equals_scipy_percentile_bootstrap():
    scores = made_up(1, 15)[0]
    ours = stats.interval(scores, resamples=40000)
    theirs = scipy.stats.bootstrap(
        (scores,), np.mean, n_resamples=40000, method="percentile", random_state=1
    ).confidence_interval
    width = theirs.high - theirs.low
    assert ours.mean == pytest.approx(scores.mean())
    assert ours.low == pytest.approx(theirs.low, abs=0.03 * width)
    assert ours.high == pytest.approx(theirs.high, abs=0.03 * width)
    assert (ours.seeds, ours.trials) == (1, 15)


def test_one_seed_paired_difference_equals_scipy_paired_bootstrap():
    a = made_up(1, 12, seed=1)[0]
    b = a + np.random.default_rng(2).normal(0.004, 0.003, 12)  # B has larger errors
    ours = stats.improvement(a, b, resamples=40000)
    theirs = scipy.stats.bootstrap(
        (a, b),
        lambda x, y: np.mean(y) - np.mean(x),
        paired=True,
        n_resamples=40000,
        method="percentile",
        random_state=3,
    ).confidence_interval
    width = theirs.high - theirs.low
    assert ours.mean == pytest.approx(b.mean() - a.mean())
    assert ours.low == pytest.approx(theirs.low, abs=0.03 * width)
    assert ours.high == pytest.approx(theirs.high, abs=0.03 * width)
    higher = stats.improvement(a, b, higher_is_better=True, resamples=40000)
    assert higher.mean == pytest.approx(-ours.mean)
    assert higher.low == pytest.approx(-ours.high, abs=0.05 * width)


def exact_crossed_quantiles(cells, level=0.95):
    """Quantiles of the crossed bootstrap mean by enumerating every equally likely draw."""
    s, n = cells.shape
    values = [
        cells[np.ix_(seeds, trials)].mean()
        for seeds in itertools.product(range(s), repeat=s)
        for trials in itertools.product(range(n), repeat=n)
    ]
    tail = (1 - level) / 2
    return np.quantile(values, [tail, 1 - tail])


def test_crossed_interval_matches_exact_enumeration():
    cells = made_up(2, 5, seed=4)
    ours = stats.interval(cells, resamples=60000)
    low, high = exact_crossed_quantiles(cells)
    width = high - low
    assert ours.mean == pytest.approx(cells.mean())
    assert ours.low == pytest.approx(low, abs=0.04 * width)
    assert ours.high == pytest.approx(high, abs=0.04 * width)
    assert (ours.seeds, ours.trials) == (2, 5)


def test_paired_difference_draws_trials_once_and_seeds_independently():
    a = made_up(2, 4, seed=5)
    b = made_up(2, 4, seed=6, shift=0.01)
    values = []
    for trials in itertools.product(range(4), repeat=4):
        for sa in itertools.product(range(2), repeat=2):
            for sb in itertools.product(range(2), repeat=2):
                values.append(b[np.ix_(sb, trials)].mean() - a[np.ix_(sa, trials)].mean())
    low, high = np.quantile(values, [0.025, 0.975])
    ours = stats.improvement(a, b, resamples=60000)
    assert ours.mean == pytest.approx(b.mean() - a.mean())
    assert ours.low == pytest.approx(low, abs=0.04 * (high - low))
    assert ours.high == pytest.approx(high, abs=0.04 * (high - low))


def test_same_runs_draws_seeds_once_for_both():
    a = made_up(2, 4, seed=8)
    b = made_up(2, 4, seed=9, shift=0.01)
    values = [
        b[np.ix_(seeds, trials)].mean() - a[np.ix_(seeds, trials)].mean()
        for trials in itertools.product(range(4), repeat=4)
        for seeds in itertools.product(range(2), repeat=2)
    ]
    low, high = np.quantile(values, [0.025, 0.975])
    ours = stats.improvement(a, b, same_runs=True, resamples=60000)
    assert ours.low == pytest.approx(low, abs=0.04 * (high - low))
    assert ours.high == pytest.approx(high, abs=0.04 * (high - low))
    with pytest.raises(ValueError, match="as many seeds"):
        stats.improvement(a, b[:1], same_runs=True)


def test_relative_improvement_is_the_ratio_of_means():
    a = made_up(1, 10, seed=7)
    b = 2.0 * a  # A's error is half of B's on every trial: every resample's ratio is 0.5
    ours = stats.improvement(a, b, relative=True)
    assert ours.mean == pytest.approx(0.5)
    assert ours.low == pytest.approx(0.5) and ours.high == pytest.approx(0.5)


def test_intervals_are_reproducible_and_checked():
    cells = made_up(3, 6)
    assert stats.interval(cells) == stats.interval(cells)
    with pytest.raises(ValueError, match="same test trials"):
        stats.improvement(cells, cells[:, :5])
    with pytest.raises(ValueError, match="NaN"):
        stats.interval([0.1, np.nan])


@pytest.mark.parametrize(
    "expect, low, high, margin, want",
    [
        ("better", 0.01, 0.02, 0.0, "reproduced"),
        ("better", -0.01, 0.02, 0.0, "inconclusive"),
        ("better", -0.02, -0.01, 0.0, "contradicted"),
        ("better", -0.001, 0.004, 0.005, "contradicted"),  # any gain below the margin
        ("better", -0.001, 0.006, 0.005, "inconclusive"),
        ("better", 0.001, 0.004, 0.005, "reproduced"),  # significant, if small
        ("at_least_as_good", -0.004, 0.01, 0.005, "reproduced"),
        ("at_least_as_good", -0.006, 0.01, 0.005, "inconclusive"),
        ("at_least_as_good", -0.02, -0.006, 0.005, "contradicted"),
        ("no_better", -0.01, 0.004, 0.005, "reproduced"),
        ("no_better", -0.01, 0.006, 0.005, "inconclusive"),
        ("no_better", 0.006, 0.02, 0.005, "contradicted"),
    ],
)
def test_verdict_rules(expect, low, high, margin, want):
    assert stats.verdict(expect, low, high, margin) == want
    assert stats.verdict(expect, low, high, margin, seeds=2) == want
    # One seed per config: the interval leaves out the variation between trainings.
    assert stats.verdict(expect, low, high, margin, seeds=1) == "inconclusive"


def test_combined_verdicts():
    assert stats.combine(["reproduced", "reproduced"]) == "reproduced"
    assert stats.combine(["reproduced", "inconclusive"]) == "inconclusive"
    assert stats.combine(["reproduced", "contradicted"]) == "contradicted"
    assert stats.combine([]) == "inconclusive"
    with pytest.raises(ValueError, match="choose one of"):
        stats.verdict("worse", 0, 1)


@pytest.mark.parametrize(
    "expect,mean,margin,want",
    [
        ("better", 0.002, 0.005, 0.003),  # hi < margin decides first: 0.005 - 0.002
        ("better", 0.004, 0.005, 0.004),  # lo > 0 decides first
        ("better", -0.003, 0.005, 0.008),  # only hi < margin can be reached
        ("better", 0.009, 0.005, 0.009),
        ("at_least_as_good", 0.001, 0.005, 0.006),  # lo > -margin
        ("at_least_as_good", -0.008, 0.005, 0.003),  # hi < -margin
        ("at_least_as_good", -0.005, 0.005, 0.0),  # on the only bound
        ("no_better", 0.001, 0.005, 0.004),
        ("no_better", 0.007, 0.005, 0.002),
    ],
)
def test_decision_distance_is_where_verdict_changes(expect, mean, margin, want):
    """Written out by hand, and checked against `verdict` itself: an interval centred on the
    mean is decided just inside the distance and not just outside it."""
    distance = stats.decision_distance(expect, mean, margin)
    assert distance == pytest.approx(want, abs=1e-12)
    if distance > 0:
        inside, outside = 0.999 * distance, 1.001 * distance
        assert stats.verdict(expect, mean - inside, mean + inside, margin) != "inconclusive"
        assert stats.verdict(expect, mean - outside, mean + outside, margin) == "inconclusive"


def two_way(rng, seeds, trial_effect, seed_sd, residual_sd, shift=0.0):
    """`[S, N]` cells: trial effects given, seed effects and residuals drawn."""
    seed_effect = rng.normal(0.0, seed_sd, (seeds, 1))
    return (
        shift + trial_effect + seed_effect + rng.normal(0, residual_sd, (seeds, len(trial_effect)))
    )


def test_variance_components_recover_the_generating_variances():
    rng = np.random.default_rng(3)
    cells = two_way(rng, 400, rng.normal(0.0, 1.5, 400), seed_sd=2.0, residual_sd=0.5)
    seed_var, trial_var, residual_var = stats.variance_components(cells)
    np.testing.assert_allclose([seed_var, trial_var, residual_var], [4.0, 2.25, 0.25], rtol=0.2)
    with pytest.raises(ValueError, match="2 seeds and 2 trials"):
        stats.variance_components(cells[:1])


def test_projected_half_width_matches_repeated_experiments():
    """The projection's half-width at S seeds against the spread of the mean gain over 4000
    simulated experiments of S seeds per config on N fresh trials (z times its standard
    deviation), from components estimated on one large experiment; and S is the first seed
    count whose projected half-width is below the one deciding needs."""
    rng = np.random.default_rng(4)
    n, shared_sd, gap_sd, seed_sd, residual_sd, gain = 10, 0.01, 0.002, 0.003, 0.002, 0.0015

    def experiment(seeds):
        shared = rng.normal(0.05, shared_sd, n)  # cancels in the pairing
        gap = rng.normal(0.0, gap_sd, n)
        a = two_way(rng, seeds, shared + gap, seed_sd, residual_sd)
        b = two_way(rng, seeds, shared, seed_sd, residual_sd, shift=gain)
        return a, b

    big_a, big_b = experiment(300)
    projection = stats.seeds_to_decide(big_a, big_b, "better", 0.004)
    assert projection.needed_half_width == pytest.approx(0.004 - (big_b.mean() - big_a.mean()))
    for seeds in (2, 6):
        gains = [b.mean() - a.mean() for a, b in (experiment(seeds) for _ in range(4000))]
        want = projection.z * np.std(gains)
        assert projection.half_width(seeds) == pytest.approx(want, rel=0.1), seeds
    assert projection.seeds is not None and not projection.more_than
    assert projection.half_width(projection.seeds) < projection.needed_half_width
    assert projection.half_width(projection.seeds - 1) >= projection.needed_half_width


def test_no_number_of_seeds_decides_when_the_trials_alone_straddle_the_bound():
    rng = np.random.default_rng(5)
    shared = rng.normal(0.05, 0.01, 7)
    a = two_way(rng, 3, shared + rng.normal(0.0, 0.01, 7), 0.0005, 0.0005)
    b = two_way(rng, 3, shared, 0.0005, 0.0005)
    projection = stats.seeds_to_decide(a, b, "at_least_as_good", 0.002)
    assert projection.seeds is None
    assert projection.half_width() >= projection.needed_half_width
    # Near-identical trainings and a large gain: the fewest seeds that count suffice.
    close = stats.seeds_to_decide(a, a + 0.02, "better", 0.002)
    assert close.seeds == stats.MIN_SEEDS
