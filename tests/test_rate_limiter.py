"""bpp.algos.RateLimiter alone: the ratio, its boundaries, the error buffer and a resume."""

import json
import math
from fractions import Fraction

import pytest

from bpp.algos import RateLimiter, SACConfig
from bpp.algos.sac import sac_rate_limiter


def _sb3_updates(transitions: int, learning_starts: int, train_freq: int, gradient_steps: int,
                 n_envs: int) -> int:  # fmt: skip
    """SB3's learn loop, step by step: gradient_steps every train_freq vector steps of
    n_envs transitions, once num_timesteps > learning_starts."""
    updates = 0
    for vector_step in range(1, transitions // n_envs + 1):
        if vector_step % train_freq == 0 and vector_step * n_envs > learning_starts:
            updates += gradient_steps
    return updates


def test_nothing_is_due_up_to_the_min_size_and_the_ratio_after_it():
    limiter = RateLimiter(1.0, min_size_to_sample=10)
    assert [limiter.target(t) for t in (0, 9, 10, 11, 12, 42)] == [0, 0, 0, 1, 2, 32]
    limiter.insert(10)
    assert limiter.owed == 0 and not limiter.can_sample()
    limiter.insert(1)
    assert limiter.owed == 1 and limiter.can_sample() and not limiter.can_sample(2)


def test_a_float_ratio_is_rounded_first_so_a_third_samples_at_the_third_insert():
    third = RateLimiter(1 / 3)
    assert [third.target(t) for t in range(7)] == [0, 0, 0, 1, 1, 1, 2]
    assert RateLimiter(0.1).target(10) == 1  # 0.1 * 10 is 0.9999999999999999 unrounded
    assert RateLimiter(4.0, 10).target(12) == 8


def test_the_sb3_schedule_is_a_fraction_counted_in_whole_periods_and_exact():
    cfg = SACConfig(learning_starts=20, train_freq=2, gradient_steps=3)
    limiter = sac_rate_limiter(cfg, n_envs=8)
    assert limiter.samples_per_insert == Fraction(3, 16) and limiter.insert_period == 16
    for t in range(0, 200, 8):  # whole vector steps of 8 envs
        assert limiter.target(t) == _sb3_updates(t, 20, 2, 3, 8), t
    # A Fraction stays exact where a float's product, rounded or not, is one short.
    rounds = 10**7
    assert RateLimiter(Fraction(3, 11), insert_period=11).target(11 * rounds) == 3 * rounds
    assert RateLimiter(3 / 11, insert_period=11).target(11 * rounds) == 3 * rounds - 1


def test_the_replay_ratio_config_is_the_ratio_from_learning_starts():
    limiter = sac_rate_limiter(SACConfig(learning_starts=10, replay_ratio=0.25), n_envs=8)
    assert limiter == RateLimiter(0.25, 10, None, 1)  # n_envs plays no part
    assert limiter.target(42) == 8


def test_the_target_never_decreases_and_owed_is_never_negative():
    for limiter in (RateLimiter(0.37, 5), RateLimiter(Fraction(5, 12), 7, insert_period=12)):
        targets = [limiter.target(t) for t in range(300)]
        assert targets == sorted(targets)
        limiter.insert(30)
        limiter.sample(limiter.target() + 5)  # ahead of the ratio (a caller's choice)
        assert limiter.owed == 0 and not limiter.can_sample() and limiter.can_insert()


def test_the_error_buffer_bounds_what_may_be_owed_while_taking_data():
    limiter = RateLimiter(1.0, 0, error_buffer=4)
    limiter.insert(4)
    assert limiter.owed == 4 and limiter.can_insert()  # at the buffer: still takes data
    limiter.insert(1)
    assert limiter.owed == 5 and not limiter.can_insert()
    limiter.sample(1)
    assert limiter.can_insert()
    tight = RateLimiter(1.0, 0, error_buffer=0)
    assert tight.can_insert()
    tight.insert(1)
    assert not tight.can_insert()
    unbounded = RateLimiter(1.0)
    unbounded.insert(10**9)
    assert unbounded.can_insert() and unbounded.owed == 10**9


def test_achieved_is_samples_per_insert_beyond_the_min_size():
    limiter = RateLimiter(0.5, 8)
    assert limiter.achieved() == 0.0
    limiter.insert(8)
    assert limiter.achieved() == 0.0
    limiter.insert(32)
    limiter.sample(16)
    assert limiter.achieved() == 0.5


def test_a_resumed_limiter_goes_on_as_the_uninterrupted_one():
    def run(limiter: RateLimiter, legs: range) -> list[tuple[int, int, bool]]:
        trace = []
        for i in legs:
            limiter.insert(i % 5)
            if limiter.can_sample():
                limiter.sample(min(limiter.owed, 2))
            trace.append((limiter.owed, limiter.target(), limiter.can_insert()))
        return trace

    def make() -> RateLimiter:
        return RateLimiter(0.7, 6, error_buffer=3)

    whole = run(make(), range(60))
    first = make()
    head = run(first, range(30))
    state = json.loads(json.dumps(first.state_dict()))  # plain integers, as checkpoints keep
    assert state == {"inserts": first.inserts, "samples": first.samples}
    resumed = make()
    resumed.load_state_dict(state)
    assert head + run(resumed, range(30, 60)) == whole
    assert (resumed.inserts, resumed.samples) != (0, 0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"samples_per_insert": 0.0}, "samples_per_insert must be finite and > 0"),
        ({"samples_per_insert": -1.0}, "samples_per_insert"),
        ({"samples_per_insert": math.nan}, "samples_per_insert"),
        ({"samples_per_insert": math.inf}, "samples_per_insert"),
        ({"samples_per_insert": 1.0, "min_size_to_sample": -1}, "min_size_to_sample"),
        ({"samples_per_insert": 1.0, "error_buffer": -1}, "error_buffer"),
        ({"samples_per_insert": 1.0, "insert_period": 0}, "insert_period"),
    ],
)
def test_bad_settings_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RateLimiter(**kwargs)


@pytest.mark.parametrize(
    "state",
    [{"inserts": 3}, {"inserts": -1, "samples": 0}, {"inserts": 1, "samples": 2.5},
     {"inserts": True, "samples": 0}, {"inserts": "3", "samples": 0}],
)  # fmt: skip
def test_a_bad_state_is_refused_and_changes_nothing(state):
    limiter = RateLimiter(1.0)
    limiter.insert(7)
    with pytest.raises(ValueError, match="rate limiter state"):
        limiter.load_state_dict(state)
    assert (limiter.inserts, limiter.samples) == (7, 0)
    with pytest.raises(ValueError, match="negative"):
        limiter.insert(-1)
    with pytest.raises(ValueError, match="negative"):
        limiter.sample(-1)
