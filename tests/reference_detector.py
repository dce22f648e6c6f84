"""A plain reference of the online MAP detector: one Python object per particle, each evidence
recomputed from its statistics with a fresh Cholesky (the paper's Figure 8 read literally).

Kept as the benchmark's baseline and the tests' second opinion: same conventions, same resampling
calls (so the same random draws) as :class:`cst_torchrl.changepoint.ChangepointDetector`.
"""

from __future__ import annotations

import math

import torch

from cst_torchrl.changepoint.sor import counter_uniform, stratified_optimal_resample
from cst_torchrl.regression import EvidencePrior, SufficientStats


class _Particle:
    def __init__(self, j, q, prev, m, dtype):
        self.j, self.q, self.prev = j, q, prev
        self.A = torch.zeros(m, m, dtype=dtype)
        self.b = torch.zeros(m, dtype=dtype)
        self.z = torch.zeros(m, dtype=dtype)
        self.S = self.c = self.e = 0.0
        self.n = 0

    def update(self, phi, r, gamma):  # Figure 9
        self.A += torch.outer(phi, phi)
        self.z = gamma * self.z + phi
        self.b += r * self.z
        self.c = gamma * gamma * self.c + 1.0
        self.S += r * (2.0 * gamma * self.e + r * self.c)
        self.e = gamma * self.e + r * self.c
        self.n += 1


def reference_segment(models, observation, reward, *, gamma=1.0, expected_length=100.0, num_kept=30,
                      max_particles=50, prior=EvidencePrior(), motor=None, generator=None):
    """``[(start, model), ...]`` and the log-probability, for one trajectory ``[T, D]``, ``[T]``."""
    obs, y = observation.double(), reward.double()
    T = obs.shape[0]
    pri = torch.tensor([q.prior for q in models], dtype=torch.float64)
    logpi = torch.log(pri / pri.sum()).tolist()
    logp, log1mp = -math.log(expected_length), math.log1p(-1.0 / expected_length)
    feats = [q.features(obs) for q in models]

    def allowed(i):
        return [q for q, mod in enumerate(models)
                if motor is None or mod.abstraction.motor is None or mod.abstraction.motor == int(motor[i])]

    particles = [_Particle(0, q, 0.0, models[q].num_features, torch.float64) for q in allowed(0)]
    seed = torch.randint(0, 2**62, (1,), generator=generator)  # the detector's per-trajectory stream
    draws = 0
    back = {}
    for i in range(T):
        t = i + 1
        scores = []
        for p in particles:
            p.update(feats[p.q][i], float(y[i]), gamma)
            stats = SufficientStats(p.A, p.b, torch.tensor(p.S, dtype=torch.float64), torch.tensor(p.n))
            n = t - p.j
            scores.append((n - 1) * log1mp + float(stats.log_evidence(prior)) + logpi[p.q] + p.prev)
        best = max(range(len(particles)), key=lambda k: scores[k])
        back[t] = (particles[best].j, particles[best].q)
        if t == T:
            break
        if motor is not None and int(motor[t]) != int(motor[i]):
            particles = []
        elif len(particles) >= max_particles:
            u = counter_uniform(seed, torch.tensor([draws]))
            keep = stratified_optimal_resample(torch.tensor([scores], dtype=torch.float64), num_kept, u)[0]
            draws += 1
            particles = [p for p, k in zip(particles, keep.tolist()) if k]
        particles += [_Particle(t, q, scores[best] + logp, models[q].num_features, torch.float64) for q in allowed(t)]
    path, t = [], T
    while t > 0:
        path.append(back[t])
        t = back[t][0]
    return path[::-1], scores[best]
