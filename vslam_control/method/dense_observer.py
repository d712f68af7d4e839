"""The observer step of spec §4 written densely, with (n+4)×(n+4) matrices: a reference, not for use.

``observer_step`` is the spec's pseudo-code literally: M = Σ k (r − X̂b) rᵀ, Δ = −k_o Υ(M), X̂ ← exp(−hΔ) X̂
with a dense matrix exponential. It costs O(n³) per step where :class:`~vslam_control.method.observer.VslamObserver`
costs O(n); the tests use it as the oracle of the structured observer's flow step, the benchmarks as the dense
baseline.
"""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method.lie import algebra_matrix, upsilon


def expm_dense(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (dense reference; no scipy needed)."""
    norm = np.linalg.norm(a, 1)
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    b = a / (2.0 ** s)
    out = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ b / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def slam_matrix(R: np.ndarray, p: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Ψ(R, p, η) as the (n+4)×(n+4) matrix of spec §2."""
    n = eta.shape[1]
    x = np.eye(n + 4)
    x[0:3, 0:3], x[0:3, 3], x[0:3, 4:] = R, p, eta
    return x


def measurement_vectors(n: int, map_cols: np.ndarray, y: np.ndarray, a: np.ndarray, b_anchor: np.ndarray,
                        d: np.ndarray, b_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The r_k (known) and b_k (measured) of spec §2 as columns, (n+4, K) each: map, anchors, directions."""
    cols = []
    for c, yi in zip(map_cols, y):
        r, b = np.zeros(n + 4), np.zeros(n + 4)
        r[3], r[4 + c] = 1.0, -1.0
        b[0:3], b[3], b[4 + c] = yi, 1.0, -1.0
        cols.append((r, b))
    for aj, bj in zip(a, b_anchor):
        r, b = np.zeros(n + 4), np.zeros(n + 4)
        r[0:3], r[3] = aj, 1.0
        b[0:3], b[3] = bj, 1.0
        cols.append((r, b))
    for dl, bl in zip(d, b_dir):
        r, b = np.zeros(n + 4), np.zeros(n + 4)
        r[0:3], b[0:3] = dl, bl
        cols.append((r, b))
    if not cols:
        return np.zeros((n + 4, 0)), np.zeros((n + 4, 0))
    return np.array([c[0] for c in cols]).T, np.array([c[1] for c in cols]).T


def observer_step(x_hat: np.ndarray, r: np.ndarray, b: np.ndarray, k: np.ndarray, k_o: float, h: float
                  ) -> tuple[np.ndarray, float]:
    """One exact flow step of spec §4 on the dense X̂; returns the new X̂ and U before the step."""
    e = r - x_hat @ b                                  # residuals r_k − X̂b_k, columns
    m = (e * k) @ r.T                                  # M = Σ k (r − X̂b) rᵀ
    u = 0.5 * float(np.sum(k * np.sum(e * e, axis=0)))
    delta = -k_o * algebra_matrix(*upsilon(m))             # Δ = −k_o Υ(M)
    return expm_dense(-h * delta) @ x_hat, u
