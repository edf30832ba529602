"""The exported file carries the gain schedule the policy trained with (no simulator needed)."""

from __future__ import annotations

import pytest

from marta_policy.contract import Contract
from marta_policy.export import GAIN_PROFILE, trained_gains

STIFF = '{"phases":[{"name":"configured","from_s":0.0,"p_gain":[64]},{"name":"single_support","from_s":0.4,"p_gain":[200]}]}'
CONFIGURED = '{"phases":[{"name":"configured","from_s":0.0,"p_gain":[64]}]}'


def contract(gains: str | None) -> Contract:
    md = {"marta.control_period_s": "0.02"}
    if gains is not None:
        md[GAIN_PROFILE] = gains
    return Contract(md, 103, 25, [], [], [])


def test_the_trained_schedule_is_kept():
    c = contract(STIFF)
    trained_gains(c, {"contract": {GAIN_PROFILE: STIFF}})
    assert c.metadata[GAIN_PROFILE] == STIFF


def test_a_policy_trained_before_schedules_gets_none():
    c = contract(STIFF)
    trained_gains(c, {"contract": {"marta.control_period_s": "0.02"}})
    assert GAIN_PROFILE not in c.metadata


def test_a_bare_actor_gets_the_references_schedule():
    c = contract(STIFF)
    trained_gains(c, {"source": "torch module"})
    assert c.metadata[GAIN_PROFILE] == STIFF


def test_another_schedule_than_trained_is_refused():
    c = contract(STIFF)
    with pytest.raises(ValueError, match="not the one the policy trained with.*--reference ref.json"):
        trained_gains(c, {"contract": {GAIN_PROFILE: CONFIGURED}, "reference": "ref.json"})
