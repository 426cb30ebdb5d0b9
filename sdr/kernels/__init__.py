"""Compiled receiver kernels (numba): fused loops for the stages where numpy is at its floor.

Every kernel is ``@numba.njit(cache=True, nogil=True)``: compiled on its first call (about 11 s of CPU for the
receiver's set on a cold cache), then loaded from ``__pycache__`` next to these sources (or from
``NUMBA_CACHE_DIR``), and run without the GIL. The numpy implementations they replace are kept as references in
``tests/test_kernels.py``, which compares the two on the emulator's signals.
"""
