"""SFS against closed-form successor representations, and the SFS window median.

For a tabular MDP with one-hot features the successor features of a policy are the rows of
``M = (I - gamma P_pi)^-1`` (the successor representation). The state-action SFs are
``psi(s, a) = e_s + gamma P_a[s] M``, so ``mean_a psi(s, a)`` must equal ``M[s]`` for the
uniform random policy and SFS must equal the cosine of the closed-form rows.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from torchrl_sfl.landmarks.sfs import masked_sfs, normalize, sfs, state_sf, window_median


def _chain_mdp(n: int) -> np.ndarray:
    """``P[a, s, s']`` of an n-state chain, actions left/stay/right, walls at both ends."""
    P = np.zeros((3, n, n))
    for s in range(n):
        for a, step in enumerate((-1, 0, 1)):
            P[a, s, min(max(s + step, 0), n - 1)] = 1.0
    return P


def _grid_mdp(w: int, h: int) -> np.ndarray:
    """``P[a, s, s']`` of a w x h grid, actions up/down/left/right, walls block."""
    n = w * h
    P = np.zeros((4, n, n))
    for y in range(h):
        for x in range(w):
            s = y * w + x
            for a, (dx, dy) in enumerate(((0, -1), (0, 1), (-1, 0), (1, 0))):
                nx_, ny_ = min(max(x + dx, 0), w - 1), min(max(y + dy, 0), h - 1)
                P[a, s, ny_ * w + nx_] = 1.0
    return P


def _closed_form(P: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """(M, psi_sa) for the uniform random policy with one-hot features."""
    A, n, _ = P.shape
    P_pi = P.mean(axis=0)
    M = np.linalg.inv(np.eye(n) - gamma * P_pi)
    psi_sa = np.eye(n)[:, None, :] + gamma * np.einsum("asj,jk->sak", P, M)  # (n, A, n)
    return M, psi_sa


def _cosine(M: np.ndarray) -> np.ndarray:
    Mn = M / np.linalg.norm(M, axis=1, keepdims=True)
    return Mn @ Mn.T


@pytest.mark.parametrize(
    "P, gamma",
    [(_chain_mdp(7), 0.9), (_chain_mdp(5), 0.5), (_grid_mdp(4, 3), 0.95)],
    ids=["chain7-0.9", "chain5-0.5", "grid4x3-0.95"],
)
def test_state_sf_and_sfs_match_closed_form(P, gamma):
    M, psi_sa = _closed_form(P, gamma)
    psi = torch.from_numpy(psi_sa)
    # sanity of the closed form itself: psi(s, a) satisfies the Bellman equation of pi_bar
    n = M.shape[0]
    bellman = np.eye(n)[:, None, :] + gamma * np.einsum("asj,jk->sak", P, psi_sa.mean(axis=1))
    np.testing.assert_allclose(psi_sa, bellman, atol=1e-10)

    # state SF = row of M for the uniform policy (mean over actions, unnormalised)
    np.testing.assert_allclose(state_sf(psi, normalized=False).numpy(), M, atol=1e-10)
    # normalised state SF has unit norm and the direction of M's row
    ssf = state_sf(psi)
    np.testing.assert_allclose(ssf.norm(dim=-1).numpy(), np.ones(n), atol=1e-10)
    np.testing.assert_allclose(ssf.numpy(), M / np.linalg.norm(M, axis=1, keepdims=True), atol=1e-10)
    # SFS = cosine similarity of the closed-form rows
    S = sfs(ssf, ssf).numpy()
    np.testing.assert_allclose(S, _cosine(M), atol=1e-10)
    np.testing.assert_allclose(np.diag(S), np.ones(n), atol=1e-10)
    np.testing.assert_allclose(S, S.T, atol=1e-12)
    # normalise after averaging (the authors' code), not before: the two differ here
    avg_of_normalised = normalize(normalize(psi).mean(dim=-2))
    assert not torch.allclose(avg_of_normalised, ssf, atol=1e-6)


def test_sfs_decreases_with_distance_on_a_chain():
    # A behavioural property the landmark graph relies on: on a chain, SFS to a state falls
    # monotonically with the number of steps away from it.
    M, psi_sa = _closed_form(_chain_mdp(9), 0.9)
    ssf = state_sf(torch.from_numpy(psi_sa))
    row = sfs(ssf[4:5], ssf)[0]
    left, right = row[:5].flip(0), row[4:]
    assert torch.all(left[:-1] > left[1:]) and torch.all(right[:-1] > right[1:])


def test_sfs_batched_shapes_and_masking():
    g = torch.Generator().manual_seed(0)
    q = normalize(torch.randn(6, 8, generator=g))
    lm = normalize(torch.randn(4, 8, generator=g))
    out = sfs(q, lm)
    assert out.shape == (6, 4)
    np.testing.assert_allclose(
        out.numpy(), torch.nn.functional.cosine_similarity(q[:, None], lm[None], dim=-1).numpy(), atol=1e-6
    )
    valid = torch.tensor([True, False, True, False])
    m = masked_sfs(q, lm, valid)
    assert torch.isneginf(m[:, ~valid]).all()
    assert torch.equal(m[:, valid], out[:, valid])
    with pytest.raises(ValueError, match="width"):
        sfs(q, torch.zeros(4, 7))
    with pytest.raises(ValueError, match=r"\(\*batch, A, d\)"):
        state_sf(torch.zeros(3))


def test_normalize_handles_zero_vector():
    out = normalize(torch.tensor([[0.0, 0.0], [3.0, 4.0]]))
    assert torch.equal(out[0], torch.zeros(2))
    assert torch.allclose(out[1], torch.tensor([0.6, 0.8]))


def _reference_median(history: torch.Tensor, count: torch.Tensor | None) -> torch.Tensor:
    B, W, L = history.shape
    out = torch.empty(B, L)
    for b in range(B):
        c = W if count is None else min(max(int(count[b]), 1), W)
        for j in range(L):
            vals = sorted(history[b, W - c :, j].tolist())
            out[b, j] = vals[(c - 1) // 2]  # lower median
    return out


def test_window_median_full_windows_exact():
    g = torch.Generator().manual_seed(1)
    for W in (1, 2, 3, 8):
        h = torch.rand(5, W, 4, generator=g)
        assert torch.equal(window_median(h), _reference_median(h, None))
    # hand case: W=4, lower median of (0.4, 0.1, 0.3, 0.2) is 0.2
    h = torch.tensor([[[0.4], [0.1], [0.3], [0.2]]])
    assert window_median(h).item() == pytest.approx(0.2)


def test_window_median_partial_windows_exact():
    g = torch.Generator().manual_seed(2)
    W, L, B = 8, 5, 10
    h = torch.rand(B, W, L, generator=g)
    count = torch.tensor([1, 2, 3, 4, 5, 6, 7, 8, 0, 12])  # 0 -> 1, 12 -> W (clamped)
    assert torch.equal(window_median(h, count), _reference_median(h, count))
    # only the last `count` entries count: stale values in front must not leak in
    h = torch.tensor([[[9.0], [9.0], [0.1], [0.5], [0.3]]])
    assert window_median(h, torch.tensor([3])).item() == pytest.approx(0.3)
    assert window_median(h, torch.tensor([2])).item() == pytest.approx(0.3)  # lower of (0.5, 0.3)
    assert window_median(h, torch.tensor([1])).item() == pytest.approx(0.3)
    # -inf entries (unused landmark slots) stay -inf for every count
    h = torch.tensor([[[0.2, -float("inf")], [0.4, -float("inf")], [0.6, -float("inf")]]])
    out = window_median(h, torch.tensor([2]))
    assert out[0, 0].item() == pytest.approx(0.4) and torch.isneginf(out[0, 1])
    with pytest.raises(ValueError, match=r"\(B, W, L\)"):
        window_median(torch.zeros(3, 4))


def test_centred_sf_model_subtracts_the_replay_mean_state_sf():
    from torchrl_sfl.modules import MiniGridEncoder
    from torchrl_sfl.modules.successor import SuccessorFeatureModel, SuccessorFeatureNetwork

    torch.manual_seed(0)
    enc = MiniGridEncoder(grid_size=9, feature_dim=8)
    net = SuccessorFeatureNetwork(feature_dim=8, num_actions=3)
    raw = SuccessorFeatureModel(enc, net)
    cen = SuccessorFeatureModel(enc, net, center=True)
    obs = torch.randint(0, 6, (40, 9, 9, 3), dtype=torch.uint8)
    # before an offset is set the centred model equals the raw one
    assert torch.allclose(cen.state_sf(obs), raw.state_sf(obs))
    cen.set_offset(obs)
    with torch.no_grad():
        psi = raw(obs).mean(dim=1)
    assert torch.allclose(cen.sf_offset, psi.mean(0), atol=1e-6)
    expect = (psi - psi.mean(0)) / (psi - psi.mean(0)).norm(dim=-1, keepdim=True)
    assert torch.allclose(cen.state_sf(obs), expect, atol=1e-5)
    # centring removes the shared component: mean pairwise SFS drops
    assert (cen.state_sf(obs) @ cen.state_sf(obs).T).mean() < (raw.state_sf(obs) @ raw.state_sf(obs).T).mean()
    # the training output is untouched; the offset is a buffer, so it checkpoints
    assert torch.equal(cen(obs), raw(obs)) and "sf_offset" in cen.state_dict()


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal values, NaN where the other has NaN."""
    return a.shape == b.shape and bool(((a == b) | (a.isnan() & b.isnan())).all())


def _random_history(g: torch.Generator, B: int, W: int, L: int, *, special: bool) -> torch.Tensor:
    """Histories on a coarse grid (many ties); with ``special``, NaN, +inf and -inf entries and
    whole NaN steps (a state SF that came out NaN) among them."""
    h = torch.randint(-4, 5, (B, W, L), generator=g).float() / 4
    if special:
        u = torch.rand(B, W, L, generator=g)
        h[u < 0.15] = float("nan")
        h[(u >= 0.15) & (u < 0.2)] = float("inf")
        h[(u >= 0.2) & (u < 0.3)] = -float("inf")
        rows = torch.rand(B, W, generator=g) < 0.2
        h[rows] = float("nan")
    return h


@pytest.mark.parametrize("rule", ["lower", "authors"])
def test_window_median_equals_the_sort_based_reference(rule):
    # the selection-network median against the sort it replaces: ties, NaN, infinities,
    # windows still filling (count < W, also 0 and > W: clamped), every W up to 11
    from torchrl_sfl.landmarks.sfs import window_median_reference

    g = torch.Generator().manual_seed(3)
    for trial in range(600):
        W = trial % 11 + 1
        B, L = int(torch.randint(1, 6, (1,), generator=g)), int(torch.randint(1, 9, (1,), generator=g))
        h = _random_history(g, B, W, L, special=trial % 2 == 1)
        counts = [None, torch.randint(0, W + 3, (B,), generator=g), torch.full((B,), W)]
        for count in counts:
            got, want = window_median(h, count, rule=rule), window_median_reference(h, count, rule=rule)
            assert _same(got, want), (W, count, h)
    # the paper's scale: W = 8 over 2,000 landmarks, continuous values, one window filling
    h = torch.rand(8, 8, 2000, generator=g) * 2 - 1
    count = torch.tensor([8, 8, 3, 8, 1, 8, 8, 8])
    assert torch.equal(window_median(h, count, rule=rule), window_median_reference(h, count, rule=rule))


def test_window_median_accelerator_path_equals_the_reference(monkeypatch):
    # off the CPU the shortcuts that read a flag on the host (all finite, all windows full)
    # are not taken: force that path here and check it too
    sfs_module = importlib.import_module("torchrl_sfl.landmarks.sfs")
    monkeypatch.setattr(sfs_module, "_on_host", lambda t: False)
    g = torch.Generator().manual_seed(4)
    for trial in range(300):
        W = trial % 9 + 1
        h = _random_history(g, 3, W, 5, special=trial % 3 == 0)
        for count in (None, torch.randint(0, W + 2, (3,), generator=g), torch.full((3,), W)):
            for rule in ("lower", "authors"):
                assert _same(sfs_module.window_median(h, count, rule=rule),
                             sfs_module.window_median_reference(h, count, rule=rule))


def test_selection_network_sorts_and_window_median_rejects_bad_input():
    import itertools

    from torchrl_sfl.landmarks.sfs import _selection_plan, _sorting_network

    for n in range(1, 11):  # the 0-1 principle: a network that sorts every 0/1 input sorts all inputs
        for bits in itertools.product((0, 1), repeat=n):
            v = list(bits)
            for i, j in _sorting_network(n):
                v[i], v[j] = min(v[i], v[j]), max(v[i], v[j])
            assert v == sorted(bits)
    assert len(_selection_plan(8, (3,))) < len(_sorting_network(8))
    with pytest.raises(ValueError, match="floating-point"):
        window_median(torch.zeros(2, 3, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="one entry per window"):
        window_median(torch.zeros(2, 3, 4), torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="rule"):
        window_median(torch.zeros(2, 3, 4), rule="upper")
