"""Channel-level TCE: eq. 7 differences, noise that falls with the packet count, background drift."""

import numpy as np
import pytest

from polo.array import load_array
from polo.errors import PoloError
from polo.sdr.emulator.measure import ChannelLevelTce, MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.scene import make_scene

POSITIONS_M = np.array([[0.0, 3.0, 0.0], [-2.0, 2.5, 0.0], [0.2, 0.6, 0.0], [3.5, 2.0, 0.0]])


@pytest.fixture(scope="module")
def physics():
    return ArrayPhysics.build(load_array())


def test_noiseless_snapshot_is_the_eq7_difference(physics):
    """POLO eq. 7 written out: h_i = mean over the packets of h(t_i) - h(t_0), with h(t) the reader's field at the
    tag times the tag's path to the receiver in switch state t (t_0 every element shorted, t_i element i open: the
    array's physics). In free space the reader's field is a Hertzian z-dipole's (Balanis, Antenna Theory, sec.
    4.2; near-field terms included) times its panel's gain towards the tag (3GPP TR 38.901 Table 7.3-1, the
    configured beamwidth)."""
    scene = make_scene("outdoor").without_multipath().without_drift()
    cfg = MeasurementConfig(noise=False, drift=False)
    pos = POSITIONS_M[1]
    snap = ChannelLevelTce(physics, scene, cfg).snapshot(pos, 3, np.random.default_rng(0))
    n = physics.array.count
    path = physics.received(pos, scene, np.vstack([np.zeros((1, n), dtype=bool), np.eye(n, dtype=bool)]))
    d = pos - np.array(cfg.reader_position_m)
    r = float(np.linalg.norm(d))
    k = 2 * np.pi * physics.array.frequency_hz / 299_792_458.0
    c2 = (d[2] / r) ** 2
    e_z = np.exp(-1j * k * r) * ((1 - c2) / r + (3 * c2 - 1) * (1 / (k * k * r**3) + 1j / (k * r * r)))
    off_boresight_deg = np.degrees(np.arccos(d @ np.array(cfg.reader_boresight) / r))
    gain = 10 ** (-min(12 * (off_boresight_deg / cfg.reader_beamwidth_deg) ** 2, cfg.reader_front_to_back_db) / 20)
    assert off_boresight_deg > 30  # the pattern matters here: 3.8 dB
    assert np.allclose(snap.h, e_z * gain * (path[1:] - path[0]), rtol=1e-9)
    assert snap.h.shape == (11,) and snap.noise_std.shape == (11,) and snap.packets == 3
    assert np.allclose(snap.noise_std, 0.0)


def test_noise_std_falls_with_the_square_root_of_the_packets(physics):
    tce = ChannelLevelTce(physics, make_scene("outdoor"), MeasurementConfig(drift=False))
    rng = np.random.default_rng(1)
    pos = np.repeat(POSITIONS_M[:1], 200, axis=0)
    std4 = np.array([s.noise_std for s in tce.snapshots(pos, 4, rng)])
    std16 = np.array([s.noise_std for s in tce.snapshots(pos, 16, rng)])
    assert np.median(std4) / np.median(std16) == pytest.approx(2.0, rel=0.1)


def test_noise_std_is_what_the_estimates_scatter_by(physics):
    tce = ChannelLevelTce(physics, make_scene("room"), MeasurementConfig(drift=False))
    snaps = tce.snapshots(np.repeat(POSITIONS_M[:1], 400, axis=0), 8, np.random.default_rng(2))
    h = np.array([s.h for s in snaps])
    empirical = np.sqrt(np.mean(np.abs(h - h.mean(axis=0)) ** 2, axis=0))
    reported = np.sqrt(np.mean(np.array([s.noise_std for s in snaps]) ** 2, axis=0))
    assert np.allclose(reported, empirical, rtol=0.15)


def test_single_packet_reports_the_white_noise_std(physics):
    """One packet has no scatter to measure: the std it reports is the white noise's. Measured here on the noise
    itself, the spread of 4000 one-packet estimates around the noiseless channel; and the noise follows the
    configured SNR (20 dB less, 10 times the noise)."""
    scene = make_scene("outdoor")
    pos = POSITIONS_M[0]
    clean = ChannelLevelTce(physics, scene, MeasurementConfig(noise=False, drift=False)).snapshot(
        pos, 1, np.random.default_rng(0)).h
    spreads = []
    for snr_db in (45.2, 25.2):
        tce = ChannelLevelTce(physics, scene, MeasurementConfig(drift=False, snr_db=snr_db))
        snaps = tce.snapshots(np.repeat(pos[None, :], 4000, axis=0), 1, np.random.default_rng(3))
        spread = np.sqrt(np.mean(np.abs(np.array([s.h for s in snaps]) - clean) ** 2, axis=0))
        reported = np.array([s.noise_std for s in snaps])
        assert np.allclose(reported, reported[0])  # the noise's figure, not one draw's
        assert np.allclose(reported[0], spread, rtol=0.06)  # 4000 draws: the spread is known to 1 %
        spreads.append(spread)
    assert np.allclose(spreads[1] / spreads[0], 10.0, rtol=0.05)


def test_tag_signal_falls_with_the_two_way_path(physics):
    # free space: forward and return link each 1/d, so the tag's received amplitude ~ 1/d^2
    scene = make_scene("outdoor").without_multipath()
    tce = ChannelLevelTce(physics, scene, MeasurementConfig(noise=False, drift=False))
    near, far = np.array([[0.0, 2.0, 0.0]]), np.array([[0.0, 4.0, 0.0]])
    level = [abs(tce.illumination(p, scene)[0] * physics.received(p[0], scene, tce.states[:1])[0])
             for p in (near, far)]
    assert level[0] / level[1] == pytest.approx(4.0, rel=0.15)


def test_background_drift_enters_but_stays_small_over_a_round(physics):
    scene = make_scene("room")
    quiet = ChannelLevelTce(physics, scene, MeasurementConfig(noise=False, drift=False))
    busy = ChannelLevelTce(physics, scene, MeasurementConfig(noise=False, drift=True))
    rng = np.random.default_rng(4)
    a = np.array([s.h for s in quiet.snapshots(POSITIONS_M, 8, rng)])
    b = np.array([s.h for s in busy.snapshots(POSITIONS_M, 8, rng)])
    change = np.abs(b - a) / np.abs(a)
    assert np.all(change > 0) and np.median(change) < 0.3


def test_batch_equals_single_snapshots(physics):
    tce = ChannelLevelTce(physics, make_scene("corridor"), MeasurementConfig(noise=False))
    batch = tce.snapshots(POSITIONS_M[:3, :2], 2, np.random.default_rng(5), time_s=1.0)
    for i, snap in enumerate(batch):
        single = tce.snapshot(POSITIONS_M[i], 2, np.random.default_rng(5), time_s=snap.time_s)
        assert np.allclose(single.h, snap.h)
        assert single.time_s == snap.time_s


def test_bad_packet_count_is_refused(physics):
    tce = ChannelLevelTce(physics, make_scene("outdoor"))
    with pytest.raises(PoloError):
        tce.snapshot(POSITIONS_M[0], 0, np.random.default_rng(0))


def test_default_config_numbers_follow_the_paper():
    cfg = MeasurementConfig()
    assert cfg.sample_rate_hz == 4e6 and cfg.slot_us == 50.0
    assert 0 < cfg.guard_us < cfg.slot_us / 2
    assert cfg.samples_per_state(11) == pytest.approx(4 * 45 * 4, rel=1e-9)   # 4 rounds x 45 us x 4 MS/s


def test_receiver_noise_does_not_depend_on_the_scene(physics):
    sigmas = {name: ChannelLevelTce(physics, make_scene(name)).sigma_w for name in ("outdoor", "room", "nlos")}
    assert sigmas["nlos"] == pytest.approx(sigmas["outdoor"]) and sigmas["room"] == pytest.approx(sigmas["outdoor"])


def test_another_array_definition_gives_its_own_channel_length():
    from pathlib import Path

    from polo.array import parse_array
    from polo.hw import array_path

    text = array_path("default").read_text().replace("count = 11", "count = 7").replace(
        "spacing_m = 0.08", "spacing_m = 0.1").replace("frequency_hz = 922.0e6", "frequency_hz = 866.5e6")
    array = parse_array(text, Path("seven.toml"))
    tce = ChannelLevelTce(ArrayPhysics.build(array), make_scene("room"))
    snap = tce.snapshot(np.array([1.0, 3.0, 0.0]), 4, np.random.default_rng(0))
    assert snap.h.shape == (7,) and np.all(np.isfinite(snap.h))


def test_tags_the_reader_cannot_power_are_flagged(physics):
    far_side = np.array([[5.9, 1.0, 0.0], [0.0, 3.0, 0.0]])              # 80 deg off the reader's boresight
    flagged = ChannelLevelTce(physics, make_scene("outdoor"), MeasurementConfig(noise=False, drop_unpowered=False))
    dropped = ChannelLevelTce(physics, make_scene("outdoor"), MeasurementConfig(noise=False))
    assert flagged.chip_power_dbm(far_side)[0] < -18.0 < flagged.chip_power_dbm(far_side)[1]
    a, b = flagged.snapshots(far_side, 2, np.random.default_rng(0))
    assert a.flags == ("unpowered",) and a.valid and np.all(np.isfinite(a.h)) and b.flags == ()
    c, d = dropped.snapshots(far_side, 2, np.random.default_rng(0))
    assert not c.valid and np.all(np.isnan(c.h)) and "no-reply" in c.flags and d.valid


def test_reader_panel_pattern_follows_its_beamwidth():
    from polo.sdr.emulator.measure import panel_pattern

    gain = panel_pattern(np.array([0.0, 1.0, 0.0]), 66.0, 20.0)
    half = np.radians(33.0)
    dirs = np.array([[0.0, 1.0, 0.0], [np.sin(half), np.cos(half), 0.0], [0.0, -1.0, 0.0]])
    assert np.allclose(20 * np.log10(gain(dirs)), [0.0, -3.0, -20.0])
