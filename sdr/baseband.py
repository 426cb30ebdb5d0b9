"""The decoder's baseband, made from the front end's output once its slots are aligned: the receiver's residual
DC offset and IQ image fitted against the slot levels and subtracted (:func:`remove_residual_dc_and_image`), then
the modelled carrier removed, each slot's phase undone and the reader's commands blanked (:func:`decoder_input`).
The passes over the samples are compiled (:mod:`polo.sdr.kernels.baseband`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polo.sdr.frontend import CarrierEstimate, FrontEndConfig
from polo.sdr.kernels.baseband import decoder_baseband, subtract_dc_and_image
from polo.sdr.slots import SlotAlignment


@dataclass(frozen=True)
class DecoderInput:
    """One block ready for the reply decoder, at the front end's output rate: ``x`` with the carrier model
    removed and each slot's phase undone, ``blank`` over the reader's commands and off the slot grid; ``y``
    the front end's output and ``alignment`` its slots (for TCE)."""

    x: np.ndarray
    blank: np.ndarray
    y: np.ndarray
    alignment: SlotAlignment


def remove_residual_dc_and_image(y: np.ndarray, busy: np.ndarray, carrier: CarrierEstimate, alignment: SlotAlignment,
                                 frontend: FrontEndConfig, blf_hz: float, span: int) -> bool:
    """What the front end's DC and IQ estimates left, fitted against the slot levels and subtracted from the front
    end's output ``y`` (complex64, in place; :func:`polo.sdr.kernels.baseband.subtract_dc_and_image`), on means
    over two subcarrier periods (the tag's reply averages out of them) of the slots' parts ``span`` output samples
    clear of their edges and away from the reader's commands (``busy``). Only where the front end told the DC
    offset and the carrier apart (``carrier.rotating``; else both are one constant the slot levels absorb). Whether
    ``y`` was changed (its slot levels are then to be measured again)."""
    if not carrier.rotating:
        return False
    fs_out = frontend.output_rate_hz
    block = max(2, int(round(2 * fs_out / blf_hz)))
    subtract_dc_and_image(y, busy, 2 * np.pi * carrier.freq_hz / fs_out, alignment, span, block,
                          2 * np.pi * frontend.bandwidth_hz / fs_out)
    return True


def decoder_input(y: np.ndarray, busy: np.ndarray, alignment: SlotAlignment, span: int) -> DecoderInput:
    """The block as the reply decoder takes it: the carrier model (slot levels and their transients over ``span``
    output samples of each edge) removed, each slot's phase undone, ``busy`` (the reader's commands) and the
    samples off the slot grid blanked (:func:`polo.sdr.kernels.baseband.decoder_baseband`)."""
    x, blank = decoder_baseband(y, alignment, busy, span)
    return DecoderInput(x=x, blank=blank, y=y, alignment=alignment)
