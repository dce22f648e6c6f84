"""Initiation classifiers (:class:`~cst_torchrl.learners.InitiationClassifier`) and the abstraction."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def logistic_descent(w, feats, labels, size, step, sweeps, l2):
    """Full-batch gradient descent on batched logistic models, in place on ``w [P, F]``:
    ``sweeps[p]`` steps of ``w -= step[p] * grad``, ``grad`` the gradient of ``sum_{c < size[p]}
    (softplus(z) - y z) + l2/2 ||w||^2`` with ``z = feats[p, c] . w[p]`` (the rule of
    :func:`~cst_torchrl.learners.initiation.logistic_grad`); ``feats [P, C, F]``, ``labels [P, C]``
    bool, ``size, sweeps [P]`` int64, ``step [P]``. Sums in float64."""
    P, _, F = feats.shape
    wp = np.empty(F)
    g = np.empty(F)
    for p in range(P):
        for f in range(F):
            wp[f] = w[p, f]
        for _ in range(sweeps[p]):
            for f in range(F):
                g[f] = l2 * wp[f]
            for c in range(size[p]):
                z = 0.0
                for f in range(F):
                    z += feats[p, c, f] * wp[f]
                r = 1.0 / (1.0 + math.exp(-z)) - (1.0 if labels[p, c] else 0.0)
                for f in range(F):
                    g[f] += r * feats[p, c, f]
            for f in range(F):
                wp[f] -= step[p] * g[f]
        for f in range(F):
            w[p, f] = wp[f]


@njit(cache=True, fastmath=True)
def _monomials(u, b, exponents, phi):
    """``phi[f] = prod_j (2 u[b, j] - 1)^exponents[f, j]``: the initiation classifiers' features of row ``b``."""
    for f in range(exponents.shape[0]):
        v = 1.0
        for j in range(u.shape[1]):
            x = 2.0 * u[b, j] - 1.0
            for _ in range(exponents[f, j]):
                v *= x
        phi[f] = v


@njit(cache=True, fastmath=True)
def _logit(W, r, o, phi):
    """``W[r, o] . phi``, summed in float64."""
    s = 0.0
    for f in range(phi.shape[0]):
        s += W[r, o, f] * phi[f]
    return s


@njit(cache=True, fastmath=True)
def polynomial_logits(u, exponents, W, run, out):
    """``out[b, o] = W[run[b], o] . phi(u[b])`` for every option ``o``, ``phi`` the monomials
    ``prod_j (2 u_j - 1)^exponents[f, j]`` (the initiation classifiers' features): ``u [B, d]`` in
    ``[0, 1]``, ``exponents [F, d]`` int64, ``W [R, O, F]``, ``run [B]`` int64, ``out [B, O]``."""
    phi = np.empty(exponents.shape[0])
    for b in range(u.shape[0]):
        _monomials(u, b, exponents, phi)
        for o in range(W.shape[1]):
            out[b, o] = _logit(W, run[b], o, phi)


@njit(cache=True, fastmath=True)
def polynomial_inside(u, exponents, W, run, slots, half, out):
    """The initiation sets at ``u [B, d]``: ``out[b, o]`` (bool) = ``slots[run[b], o]`` and the
    logit of :func:`polynomial_logits`, rounded to ``half``'s dtype, is at least ``half[0]``, the
    least logit whose ``torch.sigmoid`` is at least 0.5
    (:func:`~cst_torchrl.learners.initiation.half_logit`): ``sigmoid(logit) >= 0.5`` as torch
    decides it, in one pass. ``slots [R, O]`` bool."""
    phi = np.empty(exponents.shape[0])
    z = np.empty(1, dtype=half.dtype)
    for b in range(u.shape[0]):
        r = run[b]
        _monomials(u, b, exponents, phi)
        for o in range(W.shape[1]):
            if slots[r, o]:
                z[0] = _logit(W, r, o, phi)
                out[b, o] = z[0] >= half[0]
            else:
                out[b, o] = False


@njit(cache=True)
def abstract(x, columns, low, span, u):
    """An abstraction (:class:`~cst_torchrl.basis.Abstraction`) of observations ``x [B, D]`` as
    the torch path computes it, cast first to the dtype of ``low, span [d]`` and ``u [B, d]``:
    ``u[b, j] = clamp((x[b, columns[j]] - low[j]) / span[j], 0, 1)``."""
    for b in range(x.shape[0]):
        for j in range(columns.shape[0]):
            u[b, j] = x[b, columns[j]]  # the cast to u's dtype
            v = (u[b, j] - low[j]) / span[j]
            u[b, j] = min(max(v, 0.0), 1.0)


@njit(cache=True)
def initiation_logits(x, columns, low, span, exponents, W, run, u, out):
    """:func:`polynomial_logits` of raw observations ``x [B, D]``: their abstraction first
    (:func:`abstract` into the work array ``u [B, d]``)."""
    abstract(x, columns, low, span, u)
    polynomial_logits(u, exponents, W, run, out)
