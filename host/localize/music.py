"""Forward spatial smoothing and MUSIC (POLO eq. 16-18), with model-order selection and peak refinement."""

from __future__ import annotations

import numpy as np

from polo.errors import EstimationError

# Marchenko-Pastur upper edge of an m x m sample covariance of K noise vectors, (1 + sqrt(m / K))^2, at
# K = m (odd N with the minimum K; for even N, K = m + 1 and 4 is conservative).
NOISE_EIGEN_EDGE = 4.0


def smoothed_covariance(h: np.ndarray, subarrays: int) -> np.ndarray:
    """Forward spatially smoothed correlation matrix R_bar (POLO eq. 16-17).

    Eq. (16) writes the row-vector product h_k^H h_k; the correlation matrix of a column snapshot is h_k h_k^H,
    which is what this computes (the two differ by a transpose/conjugate and give the same subspaces).

    Parameters
    ----------
    h
        One calibrated channel vector h^c, shape (N,), complex (dimensionless: h / h^0).
    subarrays
        K, the number of overlapping subarrays, each of length m = N - K + 1 >= 2.

    Returns
    -------
    R_bar, shape (m, m), complex Hermitian: the mean of h_k h_k^H over the K subarrays.
    """
    n = h.shape[-1]
    m = n - subarrays + 1
    if subarrays < 1 or m < 2:
        raise EstimationError(f"cannot smooth {n} elements into {subarrays} subarrays; use fewer subarrays")
    windows = np.lib.stride_tricks.sliding_window_view(h, m)  # (K, m), row k = h[k : k + m]
    return windows.T @ windows.conj() / subarrays


def minimum_subarrays(n_elements: int) -> int:
    """Smallest K with K >= (N + 1) / 2, the paper's full-rank condition for R_bar (POLO III-E).

    Parameters
    ----------
    n_elements
        N, the array's element count.

    Returns
    -------
    K, the number of subarrays.
    """
    return (n_elements + 2) // 2


def count_paths(eigenvalues_desc: np.ndarray, noise_power: float, model_error: float) -> int:
    """Number of paths: eigenvalues of R_bar above both the noise edge and the model-error floor.

    With K = m smoothed snapshots, noise-only eigenvalues stay below (1 + sqrt(m / K))^2 sigma^2 = 4 sigma^2
    (Marchenko-Pastur edge), where sigma^2 is the calibrated noise power the snapshot itself reports; the array
    model's own misfit (``model_error``, relative power) puts a floor under the strongest eigenvalue. Information
    criteria such as MDL need many more snapshots than the K = 6 subarrays available here, and overcount.

    Parameters
    ----------
    eigenvalues_desc
        Eigenvalues of R_bar, largest first, shape (m,), in the power units of h^c (|h^c|^2).
    noise_power
        sigma^2, the calibrated per-element noise power, same units; 0 when unknown.
    model_error
        The array model's relative misfit power (dimensionless, e.g. 1e-3).

    Returns
    -------
    M, the number of paths: at least 1 and at most m - 1, since MUSIC needs a noise subspace.
    """
    lam = np.asarray(eigenvalues_desc, dtype=float)
    floor = max(NOISE_EIGEN_EDGE * noise_power, model_error * lam[0])
    return int(min(max(np.count_nonzero(lam > floor), 1), lam.size - 1))


def eigen_descending(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of R_bar (POLO eq. 17), largest eigenvalue first.

    Parameters
    ----------
    r
        R_bar, shape (m, m), complex Hermitian.

    Returns
    -------
    eigenvalues
        Shape (m,), real, descending.
    eigenvectors
        Shape (m, m), column i belonging to eigenvalue i: the first M columns span the signal subspace E_S, the
        rest the noise subspace E_N.
    """
    w, v = np.linalg.eigh(r)
    return w[::-1], v[:, ::-1]


def music_spectrum(steering: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """MUSIC pseudo-spectrum P(theta) = 1 / ||E_N^H a(theta)||^2 (POLO eq. 18).

    Parameters
    ----------
    steering
        Shape (G, m): one subarray steering vector a(theta) per grid direction, unit-modulus entries.
    noise
        E_N, shape (m, m - M): orthonormal columns spanning the noise subspace.

    Returns
    -------
    P(theta) on the grid, shape (G,), real, >= 1 / m (dimensionless; at most 1e15 where a(theta) lies in E_S).
    """
    proj = steering @ noise.conj()  # conj(a^H E_N): the same magnitudes without conjugating the grid
    denom = np.einsum("gk,gk->g", proj.real, proj.real) + np.einsum("gk,gk->g", proj.imag, proj.imag)
    return 1.0 / np.maximum(denom, 1e-15)
