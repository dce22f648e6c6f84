"""Initiation-set classifiers: logistic regression on 2nd-order polynomial features.

The paper (section 4.1): "Initiation sets were learned using logistic regression using 2nd order
polynomial features with learning rate eta = 0.1 and 100 sweeps per new data point." An option's
initiation set is first fit on the states of its segments and later refined from the successes
and failures of its executions (docs/algorithm.md, "Options and learning").

One :class:`InitiationClassifier` holds the classifiers of ``R`` runs x ``O`` options over ONE
abstraction (options with different abstractions use one classifier object per abstraction):
``weight [R, O, F]`` with ``F`` polynomial features of the abstraction's normalised state, and a
bounded data store per ``(run, option)``.

Decisions (documented, tested):

* **Features.** ``PolynomialBasis(d, order)`` evaluated at ``2 u - 1`` with ``u`` the abstraction's
  ``[0, 1]^d`` state: the same function class as polynomials of ``u`` (an affine change of
  variables), far better conditioned for gradient descent.
* **A sweep** is one full-batch gradient step on the *summed* log-loss over the stored points of a
  ``(run, option)`` (what one pass of per-point SGD at rate ``eta`` approximates), with step
  ``min(eta, 1 / L)``, ``L = lambda_max(sum_i f_i f_i^T) / 4 + l2`` the smoothness constant of
  that loss: the paper's ``eta`` where it is stable, the largest step with guaranteed descent
  where it is not (for more than a few dozen points the cap binds). Per-point SGD would be a
  Python loop over points; full-batch steps batch over all runs and options.
* **"100 sweeps per new data point"**: a call to :meth:`fit` or :meth:`add` that brings ``k`` new
  points to a ``(run, option)`` runs ``min(max_sweeps, sweeps_per_point * k)`` sweeps on that pair,
  warm-started, and none on untouched pairs. Points arriving one at a time get the paper's schedule
  exactly; the cap (1,000) bounds the cost of bulk first fits (100 sweeps for a whole segment at
  once was measured too few: 97.6 % training accuracy on separable 2-D data, 300 gave 100 %).
* **Bounded data**: each ``(run, option)`` keeps its last ``capacity`` (2,000) points in a ring
  buffer; older points are forgotten.
* **First fit with positives only** is degenerate for logistic regression (the optimum is
  ``p = 1`` everywhere). Default ``background="uniform"``: add pseudo-negatives drawn uniformly
  (from the passed generator) from the abstraction's bounds box, ``negative_ratio`` (1) per
  positive. Logistic regression of data against a uniform reference estimates the log density
  ratio, so ``p(x) > 1/2`` exactly where the segment's state density exceeds ``negative_ratio``
  times the uniform density of the box; with a quadratic logit that density is a Gaussian envelope
  fitted to the segment -- the "Gaussian-envelope" reading and the "uniform negatives" reading are
  the same model, and this one needs no extra machinery. The pseudo-negatives are stored like real
  data and age out of the ring buffer as real successes and failures arrive.
* **Unfitted** pairs have zero weights, ``p = 1/2`` everywhere, and :meth:`contains` (``p >=
  threshold``) holds everywhere: skill chaining's "initially the initiation set covers the whole
  state space". :attr:`fitted` tells them apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from cst_torchrl._kernels import KernelModule, check_backend, uses_kernels, view
from cst_torchrl._kernels import initiation as kernels
from cst_torchrl.basis import Abstraction, PolynomialBasis

__all__ = ["InitiationClassifier", "InitiationConfig", "logistic_grad", "KERNEL_MAX_PAIRS"]

#: Sweeps over fewer pairs than this run in the compiled kernel on the CPU, more in the batched
#: torch loop (300 points, 100 sweeps, one core: 1 pair 2.4 ms against 7.6 ms, 16 pairs 14.0 ms
#: against 14.4 ms, 64 pairs 50.5 ms against 48.2 ms, 500 pairs 405 ms against 305 ms).
KERNEL_MAX_PAIRS = 16


@dataclass
class InitiationConfig:
    """Settings of the options' initiation classifiers (:class:`InitiationClassifier`):
    polynomial ``order`` (paper: 2), learning rate ``lr`` (paper: 0.1), ``sweeps_per_point``
    (paper: 100) capped at ``max_sweeps`` a call, ``negative_ratio`` uniform pseudo-negatives per
    positive in the first fit (1; CST's options: 0.25, :class:`OptionConfig`), ``capacity`` stored
    points per (run, option)."""

    order: int = 2
    lr: float = 0.1
    sweeps_per_point: int = 100
    max_sweeps: int = 1000
    negative_ratio: float = 1.0
    capacity: int = 2000


def logistic_grad(w: Tensor, feats: Tensor, labels: Tensor, valid: Tensor, l2: float = 0.0) -> Tensor:
    """Gradient ``[P, F]`` of the summed cross-entropy of a batch of logistic models,
    ``sum_c valid (softplus(z) - y z) + l2/2 ||w||^2`` with ``z = feats . w``.

    Args:
        w: ``[P, F]`` weights; feats: ``[P, C, F]``; labels: ``[P, C]`` in ``{0, 1}`` (bool or
        ``w``'s dtype); valid: ``[P, C]`` (which points count; bool or ``w``'s dtype); l2: the penalty.
    """
    z = torch.einsum("pcf,pf->pc", feats, w)
    resid = (torch.sigmoid(z) - labels.to(z.dtype)) * valid.to(z.dtype)
    return torch.einsum("pc,pcf->pf", resid, feats) + l2 * w


class InitiationClassifier(KernelModule):
    """``R`` runs x ``O`` options of initiation-set classifiers over one abstraction.

    Args:
        num_runs, num_options: ``R``, ``O``.
        abstraction: maps observations ``[..., D]`` to ``[..., d]`` in ``[0, 1]``; ``None``: inputs
            are already normalised, of dimension ``dim``.
        config: :class:`InitiationConfig`: polynomial ``order`` (paper: 2), the paper's learning
            rate ``lr`` (0.1, capped at ``1/L`` per sweep, module docstring), ``sweeps_per_point``
            (paper: 100) capped at ``max_sweeps`` a call for one pair, ``negative_ratio``
            pseudo-negatives per positive for ``background="uniform"``, ``capacity`` stored points
            per ``(run, option)`` (a ring buffer of the latest).
        dim: ``d`` when ``abstraction`` is ``None``.
        l2: optional ridge on the weights (0: plain logistic regression as in the paper).
        dtype, device: of the weights and the store (float32 default).
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (:mod:`cst_torchrl._kernels`).
    Buffers: ``weight [R, O, F]``, ``store_x [R, O, C, d]`` (normalised states),
    ``store_y [R, O, C]`` (bool labels), ``size [R, O]``, ``ptr [R, O]``, ``fitted [R, O]``.
    """

    def __init__(
        self,
        num_runs: int,
        num_options: int,
        abstraction: Optional[Abstraction] = None,
        config: Optional[InitiationConfig] = None,
        *,
        dim: Optional[int] = None,
        l2: float = 0.0,
        dtype: torch.dtype = torch.float32,
        device: Optional[torch.device | str] = None,
        backend: str = "auto",
    ):
        super().__init__()
        self.backend = check_backend(backend)
        if abstraction is None and dim is None:
            raise ValueError("InitiationClassifier needs an abstraction or dim")
        d = abstraction.dim if abstraction is not None else int(dim)
        if abstraction is not None and dim is not None and int(dim) != d:
            raise ValueError(f"dim={dim} disagrees with the abstraction's {d}")
        c = self.config = InitiationConfig() if config is None else config
        self.abstraction = abstraction
        self.basis = PolynomialBasis(d, c.order)
        self._exponents = self.basis.coefficients.long()  # [F, d], for the compiled logits
        self._scratch: dict = {}
        self.num_runs, self.num_options, self.dim = int(num_runs), int(num_options), d
        self.lr, self.capacity = float(c.lr), int(c.capacity)
        self.sweeps_per_point, self.max_sweeps = int(c.sweeps_per_point), int(c.max_sweeps)
        self.l2, self.negative_ratio = float(l2), float(c.negative_ratio)
        R, O, C, F = self.num_runs, self.num_options, self.capacity, self.basis.num_features
        kw = dict(device=device)
        self.register_buffer("weight", torch.zeros(R, O, F, dtype=dtype, **kw))
        self.register_buffer("store_x", torch.zeros(R, O, C, d, dtype=dtype, **kw))
        self.register_buffer("store_y", torch.zeros(R, O, C, dtype=torch.bool, **kw))
        self.register_buffer("size", torch.zeros(R, O, dtype=torch.long, **kw))
        self.register_buffer("ptr", torch.zeros(R, O, dtype=torch.long, **kw))
        self.register_buffer("fitted", torch.zeros(R, O, dtype=torch.bool, **kw))

    @property
    def num_features(self) -> int:
        return self.basis.num_features

    def _work(self, B: int) -> np.ndarray:
        """The compiled logits' scratch ``[B, d]`` (made once per size)."""
        w = self._scratch.get(B)
        if w is None:
            w = self._scratch[B] = np.empty((B, self.dim), dtype=view(self.weight[:0]).dtype)
        return w

    # ------------------------------------------------------------------ features
    def normalise(self, x: Tensor) -> Tensor:
        """Observations ``[..., D]`` -> the abstraction's ``[..., d]`` in ``[0, 1]``."""
        x = x.to(self.weight.dtype)
        return self.abstraction(x) if self.abstraction is not None else x.clamp(0.0, 1.0)

    def features_of_unit(self, u: Tensor) -> Tensor:
        """``[..., d]`` in ``[0, 1]`` -> ``[..., F]`` (polynomial of ``2u - 1``)."""
        return self.basis(2.0 * u - 1.0)

    def features(self, x: Tensor) -> Tensor:
        """Observations ``[..., D]`` -> ``[..., F]``."""
        return self.features_of_unit(self.normalise(x))

    # ------------------------------------------------------------------ evaluation
    def logits(self, x: Tensor, run_idx: Optional[Tensor] = None, option_idx: Optional[Tensor] = None) -> Tensor:
        """Layouts: ``x [B, D]`` with ``run_idx, option_idx [B]`` -> ``[B]``; ``x [B, D]`` with
        ``run_idx [B]`` and ``option_idx=None`` -> ``[B, O]`` (every option); ``x [R, E, D]`` with
        ``run_idx=None`` -> ``[R, E, O]`` (one batched matmul)."""
        if run_idx is not None and option_idx is None and uses_kernels(self.backend, self.weight):
            out = torch.empty(x.shape[0], self.num_options, dtype=self.weight.dtype)
            run = view(run_idx.long().contiguous())
            if self.abstraction is not None and x.dim() == 2:
                columns, low, span = self.abstraction.bounds(self.weight.dtype, columns_of=x.shape[-1])
                kernels.initiation_logits(view(x.contiguous()), view(columns), view(low), view(span), view(self._exponents),
                                          view(self.weight), run, self._work(x.shape[0]), view(out))
            else:
                kernels.polynomial_logits(view(self.normalise(x).contiguous()), view(self._exponents),
                                          view(self.weight), run, view(out))
            return out
        f = self.features(x)
        if run_idx is None:
            if f.dim() != 3 or f.shape[0] != self.num_runs:
                raise ValueError("without run_idx, x must be [R, E, D] with R = num_runs")
            z = torch.bmm(f, self.weight.transpose(1, 2))  # [R, E, O]
            if option_idx is not None:
                z = z.gather(-1, option_idx.long().unsqueeze(-1)).squeeze(-1)
            return z
        run = run_idx.long()
        if option_idx is None:
            return torch.einsum("bf,bof->bo", f, self.weight[run])
        return (f * self.weight[run, option_idx.long()]).sum(-1)

    def logits_at(self, s) -> Tensor:
        """Every option's logits ``[B, O]`` at an :class:`~cst_torchrl.learners.Observed` ``s``
        (its runs), from the abstraction's view that ``s`` keeps (the same numbers as :meth:`logits`)."""
        if self.abstraction is None:
            return self.logits(s.obs, s.run)
        u = s.unit(self.abstraction, self.weight.dtype, self.backend)
        if uses_kernels(self.backend, self.weight):
            out = torch.empty(u.shape[0], self.num_options, dtype=self.weight.dtype)
            kernels.polynomial_logits(view(u), self.np("_exponents"), self.np("weight"), s.run_np, view(out))
            return out
        return torch.einsum("bf,bof->bo", self.features_of_unit(u), self.weight[s.run])

    def inside_at(self, s, slots: Optional[Tensor] = None) -> Tensor:
        """Every option's set at an :class:`~cst_torchrl.learners.Observed` ``s``: ``sigmoid(logits)
        >= 0.5`` (:meth:`logits_at`) ``[B, O]`` bool, and ``slots [R, O]`` (bool) of the row's run
        where given. On the CPU in one kernel (:func:`~cst_torchrl._kernels.initiation.polynomial_inside`)."""
        if self.abstraction is None or not uses_kernels(self.backend, self.weight):
            inside = torch.sigmoid(self.logits_at(s)) >= 0.5
            return inside if slots is None else inside & slots[s.run]
        u = s.unit(self.abstraction, self.weight.dtype, self.backend)
        out = torch.empty(u.shape[0], self.num_options, dtype=torch.bool)
        if slots is None:
            slots = self.__dict__.get("_all_slots")
            if slots is None or slots.shape != self.weight.shape[:2]:
                slots = self.__dict__["_all_slots"] = torch.ones(self.weight.shape[:2], dtype=torch.bool)
        kernels.polynomial_inside(view(u), self.np("_exponents"), self.np("weight"), s.run_np, view(slots),
                                  half_logit(self.weight.dtype), view(out))
        return out

    def prob(self, x: Tensor, run_idx: Optional[Tensor] = None, option_idx: Optional[Tensor] = None) -> Tensor:
        """Probability that ``x`` lies in the initiation set (layouts as :meth:`logits`)."""
        return torch.sigmoid(self.logits(x, run_idx, option_idx))

    def contains(self, x: Tensor, run_idx: Optional[Tensor] = None, option_idx: Optional[Tensor] = None,
                 threshold: float = 0.5) -> Tensor:
        """``prob >= threshold`` (bool; layouts as :meth:`logits`)."""
        return self.prob(x, run_idx, option_idx) >= threshold

    # ------------------------------------------------------------------ data
    def _write(self, u: Tensor, labels: Tensor, run: Tensor, opt: Tensor) -> Tensor:
        """Append normalised points to the ring buffers; returns the new-point counts ``[R, O]``."""
        R, O, C = self.num_runs, self.num_options, self.capacity
        key = run * O + opt
        n = key.shape[0]
        counts = torch.bincount(key, minlength=R * O)
        order = torch.argsort(key, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(key)
        rank[order] = torch.arange(n, device=key.device) - starts[key[order]]
        keep = rank >= counts[key] - C  # only the latest C points of a key survive this call
        ptr = self.ptr.view(-1)
        slot = (ptr[key] + rank) % C
        k, s = key[keep], slot[keep]
        self.store_x.view(R * O, C, -1)[k, s] = u[keep].to(self.store_x.dtype)
        self.store_y.view(R * O, C)[k, s] = labels[keep].bool()
        self.ptr.copy_(((ptr + counts) % C).view(R, O))
        self.size.copy_(torch.minimum(self.size + counts.view(R, O), torch.tensor(C, device=key.device)))
        return counts.view(R, O)

    def _sweep(self, new_counts: Tensor, sweeps: Optional[int]) -> Tensor:
        """Full-batch gradient steps for the touched ``(run, option)`` pairs (``new_counts > 0``):
        ``sweeps`` each, or ``min(max_sweeps, sweeps_per_point * new_count)`` when ``None``.
        Returns the touched mask ``[R, O]``."""
        touched = new_counts > 0
        pairs = touched.nonzero(as_tuple=True)
        if pairs[0].numel() == 0:
            return touched
        if sweeps is None:
            n_sw = torch.clamp(new_counts[pairs] * self.sweeps_per_point, max=self.max_sweeps)
        else:
            n_sw = torch.full_like(new_counts[pairs], int(sweeps))
        size = self.size[pairs]
        C = int(size.max())  # slots at and beyond a pair's size hold no point (the ring fills from 0)
        u = self.store_x[pairs][:, :C]  # [P, C, d]
        y = self.store_y[pairs][:, :C]
        valid = torch.arange(C, device=u.device) < size.unsqueeze(-1)
        feats = self.features_of_unit(u) * valid.unsqueeze(-1).to(u.dtype)
        gram = feats.transpose(1, 2) @ feats
        L = torch.linalg.eigvalsh(gram.double())[..., -1].to(u.dtype) / 4.0 + self.l2
        step = torch.clamp(1.0 / L.clamp_min(1e-12), max=self.lr).unsqueeze(-1)  # [P, 1]
        w = self.weight[pairs].clone()
        if uses_kernels(self.backend, w) and w.shape[0] < KERNEL_MAX_PAIRS:
            kernels.logistic_descent(view(w), view(feats.contiguous()), view(y.contiguous()), view(size.contiguous()),
                                     view(step.squeeze(-1).contiguous()), view(n_sw.contiguous()), self.l2)
        else:
            yf, vf = y.to(w.dtype), valid.to(w.dtype)
            for it in range(int(n_sw.max())):
                g = logistic_grad(w, feats, yf, vf, self.l2)
                w = w - (step * (it < n_sw).unsqueeze(-1).to(step.dtype)) * g
        self.weight[pairs] = w
        self.fitted[pairs] = True
        return touched

    def _prepare(self, states, run_idx, option_idx, labels):
        u = self.normalise(states)
        n, dev = u.shape[0], u.device

        def idx(v):
            return torch.as_tensor(v, device=dev).long().reshape(-1).expand(n)

        lab = torch.ones(n, dtype=torch.bool, device=dev) if labels is None \
            else torch.as_tensor(labels, device=dev).bool().reshape(-1).expand(n)
        return u, idx(run_idx), idx(option_idx), lab

    @torch.no_grad()
    def add(self, states: Tensor, labels: Tensor, run_idx: Tensor | int, option_idx: Tensor | int, *,
            sweeps: Optional[int] = None) -> Tensor:
        """Refine from later executions: ``states [n, D]`` (observations), ``labels [n]`` (True:
        success, False: failure), indices ``[n]`` or ints. Appends to the stores, then runs
        sweeps (default: ``min(max_sweeps, sweeps_per_point * new points)`` per pair; an int
        overrides) warm-started on the touched pairs. Returns the touched mask ``[R, O]``."""
        u, run, opt, lab = self._prepare(states, run_idx, option_idx, labels)
        return self._sweep(self._write(u, lab, run, opt), sweeps)

    @torch.no_grad()
    def fit(self, states: Tensor, run_idx: Tensor | int, option_idx: Tensor | int, labels: Optional[Tensor] = None,
            *, background: str = "uniform", generator: Optional[torch.Generator] = None,
            sweeps: Optional[int] = None) -> Tensor:
        """First fit: forget the touched pairs' data and weights, store ``states [n, D]`` with
        ``labels [n]`` (default: all positive, e.g. a segment's states), add the background
        pseudo-negatives (``"uniform"``: ``negative_ratio`` per positive of each pair, uniform over
        the abstraction's bounds box, drawn from ``generator``, which must live on the classifier's
        device; ``"none"``: nothing), and sweep.
        Returns the touched mask ``[R, O]``."""
        if background not in ("uniform", "none"):
            raise ValueError(f"background must be 'uniform' or 'none', got {background!r}")
        u, run, opt, lab = self._prepare(states, run_idx, option_idx, labels)
        R, O = self.num_runs, self.num_options
        key = run * O + opt
        reset = torch.zeros(R * O, dtype=torch.bool, device=u.device)
        reset[key] = True
        reset = reset.view(R, O)
        self.weight[reset] = 0.0
        self.size[reset] = 0
        self.ptr[reset] = 0
        self.fitted[reset] = False
        if background == "uniform":
            pos = torch.bincount(key[lab], minlength=R * O)
            n_neg = torch.ceil(pos.to(torch.float64) * self.negative_ratio).long()
            neg_key = torch.repeat_interleave(torch.arange(R * O, device=u.device), n_neg)
            neg_u = torch.rand((neg_key.shape[0], self.dim), generator=generator, dtype=u.dtype, device=u.device)
            u = torch.cat([u, neg_u])
            lab = torch.cat([lab, torch.zeros_like(neg_key, dtype=torch.bool)])
            run = torch.cat([run, neg_key // O])
            opt = torch.cat([opt, neg_key % O])
        return self._sweep(self._write(u, lab, run, opt), sweeps)

    def data(self, run: int, option: int) -> tuple[Tensor, Tensor]:
        """The stored normalised states ``[k, d]`` and labels ``[k]`` of one pair (oldest first)."""
        k, C = int(self.size[run, option]), self.capacity
        start = (int(self.ptr[run, option]) - k) % C
        idx = (torch.arange(k, device=self.store_x.device) + start) % C
        return self.store_x[run, option, idx], self.store_y[run, option, idx]

    def extra_repr(self) -> str:
        return (f"R={self.num_runs}, O={self.num_options}, d={self.dim}, F={self.num_features}, "
                f"lr={self.lr}, sweeps_per_point={self.sweeps_per_point}, max_sweeps={self.max_sweeps}, "
                f"capacity={self.capacity}")


_HALF: dict = {}


def half_logit(dtype: torch.dtype) -> np.ndarray:
    """The least logit ``z`` of ``dtype`` with ``torch.sigmoid(z) >= 0.5``, as a 1-element array
    (:func:`~cst_torchrl._kernels.initiation.polynomial_inside` compares with it; ``z <= 0``, a
    few units in the last place below 0 where sigmoid rounds to 0.5). Found once per dtype by
    bisection on the bit patterns of ``-|z|`` (sigmoid is monotone), evaluated as the per-step
    sets are, on a vector."""
    h = _HALF.get(dtype)
    if h is None:
        ints = {torch.float32: torch.int32, torch.float64: torch.int64}[dtype]
        one = int(torch.tensor([1.0], dtype=dtype).view(ints))
        lo, hi = 0, one  # sigmoid(-bits(lo)) >= 0.5 holds, sigmoid(-bits(hi)) does not
        while hi - lo > 1:
            mid = (lo + hi) // 2
            z = -torch.tensor([mid] * 64, dtype=ints).view(dtype)
            lo, hi = (mid, hi) if bool((torch.sigmoid(z) >= 0.5).all()) else (lo, mid)
        h = _HALF[dtype] = (-torch.tensor([lo], dtype=ints).view(dtype)).numpy()
    return h
