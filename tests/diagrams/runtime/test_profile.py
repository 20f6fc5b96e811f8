"""The stage profile: nested stages, repeats adding up, nothing recorded outside a profile."""

import time

import pytest

from diagrams.reports.markdown import stage_lines
from diagrams.runtime.profile import StageProfile, stage


def test_nested_and_repeated_stages_add_up_under_their_parents():
    profile = StageProfile()
    with profile.active():
        with stage("training"):
            for _ in range(3):
                with stage("member"):
                    time.sleep(0.01)
        with stage("study"):
            time.sleep(0.02)
    summary = profile.summary()
    assert list(summary) == ["training", "training/member", "study"]
    assert summary["training/member"]["calls"] == 3
    assert summary["training/member"]["seconds"] >= 0.03
    assert summary["training"]["seconds"] >= summary["training/member"]["seconds"]
    top = summary["training"]["share"] + summary["study"]["share"]
    assert top == pytest.approx(1.0)
    lines = stage_lines(summary)
    assert any("member" in line and "| 3 |" in line for line in lines)


def test_a_stage_outside_an_active_profile_records_nothing_and_the_profile_is_restored():
    profile = StageProfile()
    with stage("ignored"):
        pass
    assert profile.summary() == {}
    with profile.active():
        inner = StageProfile()
        with inner.active(), stage("inner"):
            pass
        with stage("outer"):
            pass
    assert list(inner.summary()) == ["inner"]
    assert list(profile.summary()) == ["outer"]


def test_a_stage_that_raises_is_still_timed_and_closed():
    profile = StageProfile()
    with profile.active():
        with pytest.raises(RuntimeError), stage("fails"):
            raise RuntimeError("boom")
        with stage("after"):
            pass
    assert list(profile.summary()) == ["fails", "after"]


@pytest.mark.parametrize("name", ["", "a/b"])
def test_a_stage_name_must_be_plain(name):
    with StageProfile().active(), pytest.raises(ValueError, match="stage's name"), stage(name):
        pass
