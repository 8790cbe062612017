"""Table I as plain loops, for reading and as the reference the vectorized update is tested against.

Slow on purpose: one statement per line of the table, no broadcasting tricks.
"""

from __future__ import annotations

import math

import numpy as np


def update_loop(theta, eps, q, phi, g, w, R, h: float = 10.0) -> np.ndarray:
    theta = np.asarray(theta, float)
    D, B = theta.shape
    K, N = eps.shape[:2]
    Rinv = np.linalg.inv(R)
    # step 2.1: projection matrix per time step
    M = []
    for t in range(N):
        gt = g[t].reshape(B, 1)
        M.append(Rinv @ gt @ gt.T / (gt.T @ Rinv @ gt).item())
    # step 2.2: cost-to-go of every rollout from every step
    S = np.zeros((N, K))
    for k in range(K):
        for i in range(N):
            s = phi[k]
            for j in range(i, N):
                s += q[k, j]
            for j in range(i + 1, N):
                for d in range(D):
                    u = theta[d] + M[j] @ eps[k, j, d]
                    s += 0.5 * float(u @ R @ u)
            S[i, k] = s
    # step 2.3: probability of each rollout at each step
    P = np.zeros((N, K))
    for i in range(N):
        lo, hi = min(S[i]), max(S[i])
        for k in range(K):
            P[i, k] = 1.0 if hi == lo else math.exp(-h * (S[i, k] - lo) / (hi - lo))
        total = sum(P[i])
        for k in range(K):
            P[i, k] /= total
    # step 3.1: per-step update
    dth = np.zeros((N, D, B))
    for i in range(N):
        for d in range(D):
            for k in range(K):
                dth[i, d] += P[i, k] * (M[i] @ eps[k, i, d])
    # step 4: time averaging weighted by (N-i) and the kernel activation
    out = np.zeros((D, B))
    for d in range(D):
        for m in range(B):
            num = 0.0
            den = 0.0
            for i in range(N):
                num += (N - i) * w[i, m] * dth[i, d, m]
                den += (N - i) * w[i, m]
            out[d, m] = num / den
    return out
