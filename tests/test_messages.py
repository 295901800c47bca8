"""Message validation: bad fields raise ValueError naming them; versions order by stamp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.messages import EpisodeReport, MetricsReport, TensorSpec, TransitionBatch, Weights

T, E = 2, 3


def batch_fields(**over):
    fields = dict(
        actor_id="a",
        policy_version=0,
        obs=np.zeros((T, E, 5), np.float32),
        action=np.zeros((T, E, 4), np.float32),
        reward=np.zeros((T, E), np.float32),
        next_obs=np.zeros((T, E, 5), np.float32),
        terminated=np.zeros((T, E), bool),
        truncated=np.zeros((T, E), bool),
    )
    fields.update(over)
    return fields


@pytest.mark.parametrize("name", ["reward", "obs", "action", "next_obs", "terminated"])
def test_transition_batch_names_a_field_that_is_not_an_array(name):
    with pytest.raises(ValueError, match=f"TransitionBatch.{name} must be a numpy array"):
        TransitionBatch(**batch_fields(**{name: [1, 2]}))


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("seq", -1, "seq must be >= 0"),
        ("incarnation", -1, "incarnation must be >= 0"),
        ("policy_version", -2, "policy_version must be >= -1"),
        ("seq", 1.0, "seq must be an int"),
        ("seq", True, "seq must be an int"),
        ("actor_id", "", "actor_id must be a non-empty str"),
    ],
)
def test_transition_batch_checks_its_counters(field, value, match):
    with pytest.raises(ValueError, match=match):
        TransitionBatch(**batch_fields(**{field: value}))


def test_transition_batch_carries_seq_and_incarnation():
    batch = TransitionBatch(**batch_fields(seq=4, incarnation=2, policy_version=9))
    assert batch.header()["seq"] == 4 and batch.header()["incarnation"] == 2
    assert TransitionBatch(**batch_fields()).seq == 0  # defaults keep old callers working


def test_tensor_spec_numel_is_exact_beyond_int64():
    spec = TensorSpec("huge", (2**40, 2**40), 0)
    assert spec.numel == 2**80  # an int64 product would wrap to 0
    with pytest.raises(ValueError, match="covers"):
        Weights(0, (spec,), np.zeros(0, np.float32))


def test_weights_stamp_orders_incarnation_first():
    spec = (TensorSpec("a", (1,), 0),)
    old = Weights(version=50, manifest=spec, data=np.zeros(1, np.float32), incarnation=0)
    new = Weights(version=0, manifest=spec, data=np.zeros(1, np.float32), incarnation=1)
    assert new.stamp == (1, 0) and new.stamp > old.stamp
    with pytest.raises(ValueError, match="incarnation must be >= 0"):
        Weights(version=0, manifest=spec, data=np.zeros(1, np.float32), incarnation=-1)


def report_fields(k=2, **over):
    fields = dict(
        actor_id="a0",
        kind="train",
        step=10,
        policy_version=-1,
        incarnation=0,
        returns=np.zeros(k),
        lengths=np.ones(k, np.int64),
        successes=np.full(k, np.nan, np.float32),
        angle_errors=np.zeros(k, np.float32),
    )
    fields.update(over)
    return fields


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("kind", "test", "kind must be 'train' or 'eval'"),
        ("step", -1, "step must be >= 0"),
        ("returns", [0.0, 1.0], "returns must be a numpy array"),
        ("lengths", np.ones(2, np.int32), "lengths must be int64 of shape"),
        ("successes", np.zeros(3, np.float32), r"successes must be float32 of shape \(2,\)"),
        ("angle_errors", np.zeros(2), "angle_errors must be float32"),
    ],
)
def test_episode_report_names_a_wrong_field(field, value, match):
    assert EpisodeReport(**report_fields()).size == 2
    with pytest.raises(ValueError, match=match):
        EpisodeReport(**report_fields(**{field: value}))


def test_metrics_report_stores_floats_and_checks_fields():
    values = {"a": 1, "b": np.float32(0.5), "c": math.nan}
    report = MetricsReport("learner", 3, 1.0e9, values)
    values["a"] = 7  # a copy is kept
    assert report.values["a"] == 1.0 and type(report.values["b"]) is float
    assert report.header()["values"] == {"a": 1.0, "b": 0.5, "c": None}
    with pytest.raises(ValueError, match="wall_time must be a finite float"):
        MetricsReport("learner", 3, math.inf, {})
    with pytest.raises(ValueError, match=r"values\['x'\] must be a real number"):
        MetricsReport("learner", 3, 1.0, {"x": "1"})
    with pytest.raises(ValueError, match="source must be a non-empty str"):
        MetricsReport("", 3, 1.0, {})
