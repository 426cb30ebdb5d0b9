"""Signal-level emulator: the receiver's clean complex baseband from the physics, the board and the reader.

At the USRP's antenna port (before any radio impairment, the carrier at 0 Hz):

    y(t) = a_r env(t) c(s(t)) + sum_tags a_j m_j(t) r_j(s(t))

with c(s) = ``ArrayPhysics.reader_cw`` and r_j(s) = ``ArrayPhysics.received`` for the switch state s(t) from the
board's `SwitchTimeline`, env(t) the reader's PIE envelope, m_j(t) the tag's reflection state (+1/-1 during a
reply, 0 otherwise). Levels follow the link budget of `polo.sdr.emulator.measure` so that the signal chain
and the channel-level model face the same SNR: a_j is the reader's field at the tag (the caller passes the
channel-level model's illumination, reader panel pattern included), and the carrier is scaled so that it
stands ``MeasurementConfig.cw_over_reference_tag_db`` above the tag's modulated signal at the budget's
reference point (``reference_tag`` = its amplitude there). The channel is
evaluated per unique switch state on a coarse time grid (background drift) and interpolated per slot; the
switch transition is a first-order settling of ``switch_tau_us`` (BF1101WR gate RC behind an MSP430 pin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from polo.sdr.emulator.measure import MeasurementConfig
from polo.sdr.emulator.physics import ArrayPhysics
from polo.sdr.emulator.reader import ReaderConfig, ReaderSchedule, TagSpec
from polo.sdr.emulator.scene import Scene
from polo.sdr.emulator.timeline import SwitchTimeline
from polo.sdr.gen2.pie import pie_envelope
from polo.sdr.gen2.tag_encoding import reply_waveform


@dataclass(frozen=True)
class SignalConfig:
    """Emulated scene-level signal settings.

    ``reader_position_m``: the reader's antenna on the robot (world frame, metres), as in `MeasurementConfig`.
    ``drift_step_s``: time grid on which the drifting background is evaluated and interpolated.
    """

    sample_rate_hz: float = 4e6
    reader_position_m: tuple[float, float, float] = MeasurementConfig().reader_position_m
    cw_over_reference_tag_db: float = MeasurementConfig().cw_over_reference_tag_db
    switch_tau_us: float = 0.3
    drift_step_s: float = 2e-3


def channel_per_change(
    physics: ArrayPhysics,
    scene: Scene,
    source_m: np.ndarray,
    timeline: SwitchTimeline,
    drift_step_s: float,
) -> np.ndarray:
    """Received phasor for every timeline row (K,), with the background drift sampled at the row times."""
    # Rows as integer codes (one bit per element): np.unique on integers, not on (K, N) rows.
    codes = timeline.open.astype(np.int64) @ (np.int64(1) << np.arange(timeline.open.shape[1], dtype=np.int64))
    _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    unique = timeline.open[first]
    t = timeline.change_times_s
    grid = np.arange(max(t[0], 0.0), max(t[-1], 0.0) + 2 * drift_step_s, drift_step_s)
    if not scene.people:
        grid = grid[:1]
    values = physics.received_grid(np.asarray(source_m, float), scene, unique, grid)    # (T, U)
    if grid.size == 1:
        return values[0, inverse]
    pos = np.clip((t - grid[0]) / drift_step_s, 0, grid.size - 1.000001)
    i0 = pos.astype(np.int64)
    frac = pos - i0
    return values[i0, inverse] * (1 - frac) + values[i0 + 1, inverse] * frac


@numba.njit(cache=True, nogil=True)
def switched_mix(idx: np.ndarray, rows: np.ndarray, before: np.ndarray, r: float, env: np.ndarray, mods: np.ndarray,
                 amps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """env (c + sum_j a_j m_j h_j) per sample, where the carrier c (``rows[0]``) and each tag's channel h_j
    (``rows[1 + j]``) take the switch state's value ``rows[:, idx[n]]`` through the switches' first-order
    settling y[n] = x[n] + r (y[n - 1] - x[n]), from the values ``before`` the first sample.

    ``rows`` (1 + J, K), ``mods`` (J, n) the tags' reflection states, ``amps`` (J,) their illumination. Returns
    the block (n,) and every channel's settled value at its last sample (1 + J,).
    """
    n = idx.size
    channels = rows.shape[0]
    out = np.empty(n, dtype=np.complex64)
    state = before.copy()
    for k in range(n):
        i = idx[k]
        x = rows[0, i]
        state[0] = x + r * (state[0] - x)
        acc = state[0]
        for c in range(1, channels):
            x = rows[c, i]
            state[c] = x + r * (state[c] - x)
            acc += amps[c - 1] * mods[c - 1, k] * state[c]
        out[k] = acc * env[k]
    return out, state


def overlay(dst: np.ndarray, i0: int, wave: np.ndarray) -> None:
    """Write ``wave`` into ``dst`` from index ``i0`` (which may be negative or run past the end: an event that
    began in an earlier block of a stream or ends in a later one)."""
    a, b = max(i0, 0), min(i0 + wave.size, dst.size)
    if b > a:
        dst[a:b] = wave[a - i0 : b - i0]


def reader_envelope(cfg: ReaderConfig, schedule: ReaderSchedule, n: int, fs: float, t0_s: float = 0.0) -> np.ndarray:
    """The reader's amplitude over the capture: 1 (CW) with the PIE commands' low pulses."""
    env = np.ones(n, dtype=np.float32)
    timing = cfg.timing
    t1_s = t0_s + n / fs
    for cmd in schedule.commands:
        if cmd.start_s >= t1_s or cmd.start_s + cmd.duration_s < t0_s:
            continue
        start = (cmd.start_s - t0_s) * fs
        i0 = int(np.floor(start))
        e = pie_envelope(
            cmd.bits,
            tari_s=timing.tari_s,
            rtcal_s=timing.rtcal_s,
            trcal_s=timing.trcal_s if cmd.query else None,
            sample_rate_hz=fs,
            depth=cfg.depth,
            time_offset_s=-(start - i0) / fs,
        )
        overlay(env, i0, e)
    return env


@dataclass(frozen=True)
class CleanCapture:
    """The clean baseband and its levels: ``carrier_power`` = |CW in t_0|^2, ``reference_tag_power`` the
    SNR reference (the tag's power at the budget's reference point); ``settled``: the switched channels'
    values at the last sample (``"cw"`` and each tag's EPC), where the next block of a stream goes on from."""

    samples: np.ndarray
    carrier_power: float
    reference_tag_power: float
    settled: dict[str, complex]


def render(
    physics: ArrayPhysics,
    scene: Scene,
    timeline: SwitchTimeline,
    reader: ReaderConfig,
    schedule: ReaderSchedule,
    tags: tuple[TagSpec, ...],
    config: SignalConfig = SignalConfig(),
    *,
    n_samples: int,
    tag_amplitudes: tuple[complex, ...],
    reference_tag: float,
    t0_s: float = 0.0,
    reader_on_until_s: float | None = None,
    settled: dict[str, complex] | None = None,
) -> CleanCapture:
    """Clean complex baseband (``n_samples`` from time ``t0_s``) at the receiver port.

    ``tag_amplitudes[j]``: the reader's field at tag j; ``reference_tag``: |tag signal| in t_0 at the budget's
    reference point, which the carrier level and the SNR refer to. Events of ``schedule`` that begin before
    ``t0_s`` or end after the block are cut at its edges, and ``settled`` (the previous block's
    :attr:`CleanCapture.settled`) carries the switches' settling across, so consecutive blocks render one
    continuous stream.
    """
    fs = config.sample_rate_hz
    t = t0_s + np.arange(n_samples) / fs
    t1_s = t0_s + n_samples / fs
    idx = np.clip(timeline.states_at(t), 0, None)
    tau = config.switch_tau_us * 1e-6 * fs
    reader_pos = np.asarray(config.reader_position_m, float)
    ref_tag = float(reference_tag)
    start = settled or {}
    cw_rows = channel_per_change(physics, scene, reader_pos, timeline, config.drift_step_s)
    base = np.zeros((1, physics.array.count), dtype=bool)
    cw0 = abs(physics.received_grid(reader_pos, scene, base, np.zeros(1))[0, 0])
    cw_scale = ref_tag * 10 ** (config.cw_over_reference_tag_db / 20) / max(cw0, 1e-300)
    env = reader_envelope(reader, schedule, n_samples, fs, t0_s)
    if reader_on_until_s is not None:
        env[t >= reader_on_until_s] = 0.0
    rows = np.empty((1 + len(tags), cw_rows.size), dtype=complex)
    rows[0] = cw_scale * cw_rows
    mods = np.zeros((len(tags), n_samples), dtype=np.float32)
    for j, tag in enumerate(tags):
        fmt = reader.tag_reply_format(tag)
        for rep in schedule.replies:
            if rep.tag != j or rep.start_s >= t1_s or rep.start_s + fmt.reply_s(rep.bits.size) < t0_s:
                continue
            first = (rep.start_s - t0_s) * fs
            i0 = int(np.ceil(first))
            w = reply_waveform(
                rep.bits, blf_hz=fmt.blf_hz, m=fmt.m, trext=fmt.trext, sample_rate_hz=fs,
                time_offset_s=(i0 - first) / fs,
            )
            overlay(mods[j], i0, w)
        rows[1 + j] = channel_per_change(physics, scene, np.asarray(tag.position_m, float), timeline,
                                         config.drift_step_s)
    names = ["cw"] + [tag.epc_hex for tag in tags]
    # Without a previous block the switches start settled in the first sample's state.
    first_row = rows[:, idx[0]] if n_samples else rows[:, 0]
    before = np.array([start.get(name, first_row[c]) for c, name in enumerate(names)], dtype=complex)
    amps = np.asarray(tag_amplitudes, dtype=complex).reshape(len(tags))
    y, last = switched_mix(idx, rows, before, float(np.exp(-1.0 / tau)) if tau > 0 else 0.0, env, mods, amps)
    end = {name: complex(last[c]) for c, name in enumerate(names)} if n_samples else {}
    return CleanCapture(samples=y, carrier_power=float((cw_scale * cw0) ** 2), reference_tag_power=ref_tag**2,
                        settled=end)


def frame_timeline(
    elements: int,
    duration_s: float,
    *,
    slot_us: float = 50.0,
    marker: bool = True,
    clock_ppm: float = 0.0,
    start_offset_s: float = 0.0,
) -> SwitchTimeline:
    """The firmware's frame (t_0, t_1..t_N, [all-open marker]) as an ideal timeline, for unit tests only (the
    signal chain takes its timeline from the emulated board, `signal_chain.board_timeline`): slot clock
    (1 + ppm 1e-6) slow, started at ``start_offset_s`` (all shorted before)."""
    n_frame = elements + 1 + int(marker)
    states = np.zeros((n_frame, elements), dtype=bool)
    states[1 : elements + 1] = np.eye(elements, dtype=bool)
    if marker:
        states[-1] = True
    slot_s = slot_us * 1e-6 * (1 + clock_ppm * 1e-6)
    n = int(np.ceil((duration_s - start_offset_s) / slot_s)) + 1
    k = np.arange(max(n, 1))
    times = np.concatenate([[-1.0], start_offset_s + k * slot_s])
    opens = np.concatenate([np.zeros((1, elements), bool), states[k % n_frame]])
    slot_index = np.concatenate([[-1], k % n_frame])
    return SwitchTimeline(change_times_s=times, open=opens, slot_index=slot_index)
