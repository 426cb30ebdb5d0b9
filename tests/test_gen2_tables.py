"""The shipped channel plans and reader RF modes: the regulations' and Gen2's ranges hold for every entry."""

import numpy as np
import pytest

from polo.errors import PoloError
from polo.sdr.gen2.commands import DR_VALUES, M_VALUES
from polo.sdr.gen2.regions import channel_plan, channel_plans
from polo.sdr.gen2.rf_modes import reader_mode, reader_modes


def test_fcc_plan_is_fifty_channels_across_the_band() -> None:
    fcc = channel_plan("fcc")
    assert fcc.count == 50 and fcc.hopping and fcc.max_dwell_s <= 0.4
    lo, hi = fcc.span_hz
    assert lo >= 902e6 and hi <= 928e6
    assert fcc.channel_of(915.25e6) == 25 and fcc.channel_of(930e6) is None


@pytest.mark.parametrize("key", sorted(channel_plans()))
def test_every_plan_has_distinct_channels_inside_its_span(key: str) -> None:
    plan = channel_plan(key)
    c = plan.centres_hz
    assert np.all(np.diff(c) >= plan.width_hz)
    assert [plan.channel_of(f) for f in c] == list(range(plan.count))


@pytest.mark.parametrize("mode", reader_modes(), ids=lambda m: m.name)
def test_every_mode_is_a_valid_gen2_link(mode) -> None:  # type: ignore[no-untyped-def]
    assert mode.m in M_VALUES and any(np.isclose(mode.dr, d) for d in DR_VALUES)
    assert 40e3 <= mode.blf_hz <= 640e3
    timing = mode.timing  # PieTiming validates Tari, RTcal and TRcal against Gen2's ranges
    assert np.isclose(mode.dr / timing.trcal_s, mode.blf_hz)


def test_unknown_names_say_what_to_use() -> None:
    with pytest.raises(PoloError, match="fcc"):
        channel_plan("mars")
    with pytest.raises(PoloError, match="dense-reader-m4"):
        reader_mode(99)
