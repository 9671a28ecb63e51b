"""bench/standing_reward.py: the standing reward over the command ranges, against a closed form."""

import math

import pytest


def test_standing_reward_over_uniform_commands_matches_the_closed_form(load_bench):
    """At rest the tracking terms are exp(-4 c^2) (std^2 = 0.25) of commands uniform in [-1, 1]:
    E[exp(-4 c^2)] = sqrt(pi) erf(2) / 4 = 0.4410 per component, so Go1 (weights 1.5 and 0.75)
    earns dt * (1.5 * 0.4410^2 + 0.75 * 0.4410) = 0.02 * 0.6225 per step on average."""
    bench = load_bench("standing_reward")
    e = math.sqrt(math.pi) * math.erf(2.0) / 4.0
    dt = 0.02
    free = bench.standing_reward_share("go1", 0.0, dt, 200_000, seed=0)
    assert free["standing_reward_per_step_mean"] == pytest.approx(dt * (1.5 * e * e + 0.75 * e), rel=0.01)
    assert free["share_of_commands_negative"] == 0.0
    assert free["tracking_per_step_max"] == pytest.approx(dt * 2.25)
    # a penalty of half the maximum: standing loses where the tracking terms earn less than half
    half = bench.standing_reward_share("go1", -dt * 2.25 / 2, dt, 200_000, seed=0)
    assert 0.3 < half["share_of_commands_negative"] < 1.0
    assert bench.standing_reward_share("go1", -dt * 2.25 - 1e-6, dt, 1000, seed=0)["share_of_commands_negative"] == 1.0
