"""The learners on CUDA agree with CPU (skipped without a GPU)."""

import pytest
import torch

from cst_torchrl.learners import InitiationClassifier, LinearQ, TDConfig, ridge_cv

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@cuda
def test_linear_q_on_cuda_matches_cpu():
    torch.manual_seed(0)
    R, O, A, m, B = 3, 4, 5, 16, 24
    phi, nphi = torch.rand(B, m, dtype=torch.float64), torch.rand(B, m, dtype=torch.float64)
    run, opt, act, nact = torch.randint(R, (B,)), torch.randint(O, (B,)), torch.randint(A, (B,)), torch.randint(A, (B,))
    rew, term = torch.randn(B, dtype=torch.float64), torch.rand(B) < 0.3
    out = []
    for dev in ("cpu", "cuda"):
        q = LinearQ(R, A, m, O, TDConfig(alpha=0.1), dtype=torch.float64, device=dev)
        to = lambda t: t.to(dev)
        for _ in range(3):
            q.sarsa_update(to(phi), to(act), to(rew), to(nphi), to(nact), to(term), to(run), to(opt),
                           duration=to(torch.full((B,), 2)))
            q.q_learning_update(to(phi), to(act), to(rew), to(nphi), to(term), to(run), to(opt))
        assert q.q_values(to(phi), to(run), to(opt)).device.type == dev
        out.append(q.weight.cpu())
    torch.testing.assert_close(out[0], out[1])


@cuda
def test_initiation_and_ridge_on_cuda_match_cpu():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(100, 2, generator=g, dtype=torch.float64)
    y = (x - 0.5).pow(2).sum(-1) < 0.1
    ws, lams = [], []
    for dev in ("cpu", "cuda"):
        clf = InitiationClassifier(2, 2, dim=2, dtype=torch.float64, device=dev)
        clf.fit(x.to(dev), 1, 0, y.to(dev), background="none")
        clf.fit(x[y].to(dev), 0, 1, generator=torch.Generator(device=dev).manual_seed(2))
        clf.add(x[:5].to(dev), y[:5].to(dev), 1, 0)
        ws.append(clf.weight[1, 0].cpu())
        fit = ridge_cv(x.to(dev), x.sum(-1, keepdim=True).to(dev), generator=torch.Generator().manual_seed(3))
        lams.append(fit.lam)
        assert fit.weight.device.type == dev
    torch.testing.assert_close(ws[0], ws[1])
    assert lams[0] == pytest.approx(lams[1])
