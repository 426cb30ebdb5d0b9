"""Compiled receiver kernels (numba): fused loops for the stages where numpy is at its floor.

Every kernel is ``@numba.njit(cache=True, nogil=True)``: compiled on its first call (about 45 s of CPU for the
receiver's set on a cold cache, the decoder's most of it), then loaded from ``__pycache__`` next to these sources
(or from ``NUMBA_CACHE_DIR``), and run without the GIL. The numpy implementations they replace are kept as
references in ``tests/test_kernels.py`` and ``tests/test_decoder_reference.py``, which compare the two on the
emulator's signals and the real capture.
"""

__all__ = ["baseband", "carrier_transient", "decoder", "reader_mask", "slots", "tce"]
