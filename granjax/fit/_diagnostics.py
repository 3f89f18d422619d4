r"""Convergence diagnostics of MCMC draws (NumPy): rank-normalised split-:math:`\hat R` and the
bulk and tail effective sample sizes of Vehtari, Gelman, Simpson, Carpenter & Bürkner (2021),
"Rank-normalization, folding, and localization: an improved :math:`\hat R` for assessing
convergence of MCMC", Bayesian Analysis 16(2), 667-718.

Every function takes the draws of one scalar as an array of shape ``(chains, draws)``.

- **Split chains**: each chain is cut into its first and last ``draws // 2`` draws (the middle
  draw of an odd length is dropped), giving ``2 * chains`` chains.
- **Rank normalisation**: pooled ranks :math:`r` (ties averaged) of all :math:`S` values, mapped
  to :math:`z = \Phi^{-1}((r - 3/8) / (S + 1/4))` (Blom's offsets).
- :math:`\hat R` of ``M`` chains of ``N`` draws: :math:`\sqrt{(N - 1)/N + B / (N W)}` with
  :math:`B = N \operatorname{var}(\bar\theta_m)` and :math:`W` the mean within-chain variance
  (both with ``ddof=1``); the rank-normalised version is the larger of :math:`\hat R` of the
  z-scores of the split chains and of their folded values :math:`|\theta - \operatorname{median}|`
  (the median of the split chains: for an odd length the middle draws are left out of both, as
  in ArviZ).
- **ESS**: :math:`MN / \hat\tau`, :math:`\hat\tau = -1 + 2 \sum_{t} \hat\rho_t` with the
  multi-chain autocorrelation :math:`\hat\rho_t = 1 - (W - \overline{\gamma_{t,m}})
  / \widehat{\operatorname{var}}^+` (chain autocovariances :math:`\gamma_{t,m}` by FFT, biased
  normalisation :math:`1/N`), summed over Geyer's initial positive sequence of pairs
  :math:`\hat\rho_{2k} + \hat\rho_{2k+1}` made monotone; as in Stan, the even term after the last
  pair is added where positive and :math:`\hat\tau \ge 1 / \log_{10}(MN)`. **Bulk** ESS is that
  of the rank-normalised split chains, **tail** ESS the smaller of those of the indicators
  :math:`\theta \le q_{5\%}` and :math:`\theta \le q_{95\%}` (split chains).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ess_bulk", "ess_tail", "r_hat"]


def _split(draws):
    half = draws.shape[1] // 2
    return np.concatenate([draws[:, :half], draws[:, draws.shape[1] - half:]], axis=0)


def _average_ranks(x):
    """The ranks 1..S of all values of ``x``, ties given the mean of their ranks (as
    ``scipy.stats.rankdata(x, method="average")``), in the shape of ``x``. Own code: importing
    scipy.stats for it would slow every process that summarises a posterior (benchmarks/DESIGN.md,
    "Imports")."""
    flat = np.asarray(x, float).ravel()
    order = np.argsort(flat, kind="stable")
    s = flat[order]
    first = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])  # where each run of equal values starts
    end = np.r_[first[1:], s.size]  # and where it stops (exclusive)
    ranks = np.empty(s.size)
    ranks[order] = np.repeat((first + 1 + end) / 2.0, end - first)  # mean of first+1 .. end
    return ranks.reshape(np.shape(x))


def _z_scores(draws):
    from scipy.special import ndtri

    return ndtri((_average_ranks(draws) - 0.375) / (draws.size + 0.25))


def _rhat_plain(chains):
    n = chains.shape[1]
    between = n * np.var(chains.mean(axis=1), ddof=1)
    within = np.mean(np.var(chains, axis=1, ddof=1))
    return np.sqrt((between / within + n - 1) / n)


def r_hat(draws) -> float:
    """Rank-normalised split-:math:`\\hat R` (the larger of the bulk and folded versions)."""
    draws = np.asarray(draws, float)
    if not np.all(np.isfinite(draws)) or draws.shape[1] < 4:
        return float("nan")
    split = _split(draws)
    folded = np.abs(split - np.median(split))
    return float(max(_rhat_plain(_z_scores(split)), _rhat_plain(_z_scores(folded))))


def _ess(chains) -> float:
    """Multi-chain ESS of ``chains`` (M, N) by Geyer's initial monotone sequence."""
    m, n = chains.shape
    if np.ptp(chains) < np.finfo(float).resolution:
        return float(chains.size)
    centred = chains - chains.mean(axis=1, keepdims=True)
    size = 1 << (2 * n - 1).bit_length()
    spectrum = np.fft.rfft(centred, n=size, axis=1)
    acov = np.fft.irfft(spectrum * np.conjugate(spectrum), n=size, axis=1)[:, :n] / n
    within = acov[:, 0].mean() * n / (n - 1)
    var_plus = within * (n - 1) / n + (np.var(chains.mean(axis=1), ddof=1) if m > 1 else 0.0)
    rho = 1.0 - (within - acov.mean(axis=0)) / var_plus
    rho[0] = 1.0
    # Geyer's initial positive sequence: the pairs P_k = rho_2k + rho_2k+1, k <= K, up to the
    # first that is not positive (k = j), made monotone (a running minimum)
    last = (n - 3) // 2
    pairs = rho[: 2 * (last + 1)].reshape(-1, 2).sum(axis=1)
    stop = np.flatnonzero(pairs <= 0)
    j = int(stop[0]) if stop.size else last
    tau = -1.0 + 2.0 * np.minimum.accumulate(pairs[:j]).sum()
    if rho[2 * j] > 0 or pairs[j] >= 0:  # the even term of pair j (Stan's last term)
        tau += rho[2 * j]
    tau = max(tau, 1.0 / np.log10(chains.size))
    return float(chains.size / tau)


def ess_bulk(draws) -> float:
    """Bulk effective sample size: ESS of the rank-normalised split chains."""
    draws = np.asarray(draws, float)
    if not np.all(np.isfinite(draws)) or draws.shape[1] < 4:
        return float("nan")
    return _ess(_z_scores(_split(draws)))


def ess_tail(draws) -> float:
    """Tail effective sample size: the smaller ESS of the 5 % and 95 % quantile indicators."""
    draws = np.asarray(draws, float)
    if not np.all(np.isfinite(draws)) or draws.shape[1] < 4:
        return float("nan")
    return min(_ess(_split((draws <= np.quantile(draws, q)).astype(float))) for q in (0.05, 0.95))
