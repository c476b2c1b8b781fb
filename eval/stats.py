"""Statistics over per-scenario outcomes, with numpy alone: bootstrap intervals, paired tests, power.

Conventions:

* Outcome arrays are ``[S, N]``: ``S`` seeds (runs named ``<group>/s<seed>``) by ``N`` scenarios,
  the same scenarios in every row. A single run is ``S = 1``.
* Intervals are percentile bootstraps (95%: the 2.5th and 97.5th percentiles of ``B``
  replicates), seeded and deterministic: the same inputs and ``seed`` give the same interval.
  With several seeds the bootstrap has two levels, seeds, then scenarios: a replicate adds the
  deviation of a draw of seeds (with replacement) and that of a draw of scenarios (with
  replacement, shared by all seeds: they were evaluated on the same test set). The seed-level
  deviation is widened by :func:`seed_inflation` (Student's t for ``S − 1`` degrees of freedom
  and the bootstrap's ``(S − 1) / S`` variance bias), since a handful of seeds cannot be
  resampled into an honest spread.
* A comparison of two groups is *paired*: a replicate draws the same scenarios for both (and, when
  both groups have the same number of seeds, the same seed positions, since ``CL/s0`` is
  fine-tuned from ``OL/s0``'s pre-training).
* The relative reduction is ``100 · (baseline − model) / baseline`` on the means.
* p-values: the exact McNemar test (two-sided binomial test on the discordant scenarios) for
  binary outcomes of one run each; otherwise a two-sided sign-flip permutation test of the mean
  per-scenario difference (seed-averaged).
* Power: the minimum detectable effect at power ``1 − β`` for a two-sided level-``α`` test is
  ``(z_{1−α/2} + z_{1−β}) · SE``; for paired binary outcomes with discordance
  ``ψ = P(outcomes differ)``, Connor's (1987) normal approximation gives the sample size
  ``n = (z_{1−α/2} √ψ + z_{1−β} √(ψ − δ²))² / δ²`` of a difference ``δ``, inverted here for ``δ``.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

N_BOOT = 2000
N_PERM = 10000
CI_LEVEL = 0.95

Verdict = str  # "supported" | "contradicted" | "unresolved"


def _as_2d(values) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] == 0 or a.shape[0] == 0:
        raise ValueError(f"outcomes must be [N] or [S, N] with S, N >= 1, got shape {list(np.shape(values))}")
    return a


# two-sided 97.5% quantiles of Student's t by degrees of freedom (numpy has no t distribution)
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
         10: 2.228, 12: 2.179, 15: 2.131, 20: 2.086, 30: 2.042}


def seed_inflation(num_seeds: int, level: float = CI_LEVEL) -> float:
    """Factor on the seed-level bootstrap deviations: ``t_{S−1} / z · √(S / (S − 1))``.

    A bootstrap over ``S`` seeds underestimates their spread (variance by ``(S − 1) / S``) and uses
    normal tails where ``S − 1`` degrees of freedom call for Student's t: with 3 seeds plain
    resampling resolves pure seed noise far more often than 5% of the time. 1 for a single seed.
    """
    if num_seeds <= 1:
        return 1.0
    df = num_seeds - 1
    if abs(level - 0.95) > 1e-12:
        return math.sqrt(num_seeds / df)
    t = _T975.get(df) or next((v for k, v in sorted(_T975.items()) if k >= df), 1.959964)
    return t / 1.959964 * math.sqrt(num_seeds / df)


def _group_replicates(groups: list[np.ndarray], n_boot: int, rng: np.random.Generator,
                      level: float = CI_LEVEL) -> list[np.ndarray]:
    """Two-level bootstrap replicates ``[B]`` of each group's mean (groups ``[S, N]``, same scenarios).

    Level 1 draws seeds with replacement (all scenarios), level 2 draws scenarios with replacement
    (all seeds, one draw shared by every group: the comparison is paired); a replicate is the
    estimate plus both deviations, the seed one times :func:`seed_inflation`. Groups with the same
    number of seeds share their seed draws (``CL/s0`` is fine-tuned from ``OL/s0``'s pre-training).
    """
    n = groups[0].shape[1]
    scen = rng.integers(0, n, size=(n_boot, n))
    flat = (scen + np.arange(n_boot)[:, None] * n).ravel()
    weights = np.bincount(flat, minlength=n_boot * n).reshape(n_boot, n).astype(np.float64)  # [B, N] draw counts
    seed_draws: dict[int, np.ndarray] = {}
    out = []
    for a in groups:
        s = a.shape[0]
        point = a.mean()
        per_seed_scen = weights @ a.T / n  # [B, S]: each seed's mean on each scenario draw
        scen_dev = per_seed_scen.mean(1) - point
        if s > 1:
            if s not in seed_draws:
                seed_draws[s] = rng.integers(0, s, size=(n_boot, s))
            seed_dev = a.mean(1)[seed_draws[s]].mean(1) - point
            rep = point + seed_inflation(s, level) * seed_dev + scen_dev
        else:
            rep = point + scen_dev
        out.append(rep)
    return out


def paired_replicates(groups, *, n_boot: int = N_BOOT, seed: int = 0, level: float = CI_LEVEL) -> list[np.ndarray]:
    """Joint two-level bootstrap replicates ``[B]`` of the means of several groups (``[N]`` or
    ``[S, N]`` on the same scenarios): one scenario draw per replicate for all, so any function of
    the means (a difference of reductions at two ``H_step``s) gets a paired interval."""
    return _group_replicates([_as_2d(g) for g in groups], n_boot, np.random.default_rng(seed), level)


def interval(replicates, level: float = CI_LEVEL) -> tuple[float, float]:
    """The percentile interval of bootstrap ``replicates`` (non-finite ones dropped)."""
    return _interval(np.asarray(replicates, np.float64), level)


def _interval(replicates: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float]:
    r = replicates[np.isfinite(replicates)]
    if r.size == 0:
        return (math.nan, math.nan)
    lo, hi = np.quantile(r, [(1 - level) / 2, (1 + level) / 2])
    return (float(lo), float(hi))


def bootstrap_ci(values, *, scale: float = 1.0, n_boot: int = N_BOOT, seed: int = 0,
                 level: float = CI_LEVEL) -> tuple[float, float]:
    """Percentile bootstrap interval of ``scale ·`` the mean of ``values`` (``[N]`` or ``[S, N]``)."""
    a = _as_2d(values)
    (rep,) = _group_replicates([a], n_boot, np.random.default_rng(seed), level)
    return _interval(scale * rep, level)


def reduction_pct(baseline: float, model: float) -> float:
    """``100 · (baseline − model) / baseline`` (NaN when the baseline is 0)."""
    return 100.0 * (baseline - model) / baseline if baseline else math.nan


def mcnemar_exact(baseline, model) -> float:
    """Two-sided exact McNemar p-value of paired binary outcomes ``[N]``: the binomial test of
    ``b`` (baseline 1, model 0) among the ``b + c`` discordant pairs at 1/2."""
    x, y = np.asarray(baseline, bool), np.asarray(model, bool)
    b, c = int((x & ~y).sum()), int((~x & y).sum())
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))
    return min(1.0, 2 * tail / 2 ** n)


def sign_flip_test(differences, *, n_perm: int = N_PERM, seed: int = 0) -> float:
    """Two-sided sign-flip permutation p-value of ``mean(differences) = 0`` (paired differences ``[N]``).

    ``(1 + #{|mean of flipped| ≥ |observed|}) / (1 + n_perm)``; 1.0 when all differences are 0.
    """
    d = np.asarray(differences, np.float64).ravel()
    if d.size == 0 or not np.any(d):
        return 1.0
    observed = abs(d.mean())
    rng = np.random.default_rng(seed)
    hits, chunk = 0, 1000
    for start in range(0, n_perm, chunk):
        m = min(chunk, n_perm - start)
        signs = rng.integers(0, 2, size=(m, d.size)) * 2 - 1
        hits += int((np.abs(signs @ d) / d.size >= observed * (1 - 1e-12)).sum())
    return (1 + hits) / (1 + n_perm)


def paired_comparison(baseline, model, *, binary: bool | None = None, n_boot: int = N_BOOT,
                      n_perm: int = N_PERM, seed: int = 0, level: float = CI_LEVEL) -> dict:
    """Relative reduction of ``model`` against ``baseline`` with its paired bootstrap interval and a p-value.

    Args:
        baseline / model: outcomes ``[N]`` or ``[S, N]`` on the same ``N`` scenarios.
        binary: use McNemar (binary outcomes, one seed each); default: inferred from the values.

    Returns:
        ``{"baseline": mean, "model": mean, "reduction_pct": r, "ci95": [lo, hi], "p_value": p,
        "test": "mcnemar-exact" | "sign-flip", "difference": baseline − model, "difference_ci95",
        "num_scenarios": N, "seeds": [S_baseline, S_model]}``. A model compared with itself gives
        exactly 0 with [0, 0].
    """
    a, b = _as_2d(baseline), _as_2d(model)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired outcomes need the same scenarios: {a.shape[1]} vs {b.shape[1]}")
    n = a.shape[1]
    ma, mb = _group_replicates([a, b], n_boot, np.random.default_rng(seed), level)
    with np.errstate(divide="ignore", invalid="ignore"):
        red = np.where(ma != 0, 100.0 * (ma - mb) / ma, np.nan)
    base_mean, model_mean = float(a.mean()), float(b.mean())
    if binary is None:
        binary = bool(np.isin(a, (0.0, 1.0)).all() and np.isin(b, (0.0, 1.0)).all())
    if np.array_equal(a, b):
        p, test = 1.0, "mcnemar-exact" if binary and a.shape[0] == 1 else "sign-flip"
    elif binary and a.shape[0] == 1 and b.shape[0] == 1:
        p, test = mcnemar_exact(a[0], b[0]), "mcnemar-exact"
    else:
        p, test = sign_flip_test(a.mean(0) - b.mean(0), n_perm=n_perm, seed=seed), "sign-flip"
    return {
        "baseline": base_mean, "model": model_mean,
        "reduction_pct": reduction_pct(base_mean, model_mean), "ci95": list(_interval(red, level)),
        "difference": base_mean - model_mean, "difference_ci95": list(_interval(ma - mb, level)),
        "p_value": float(p), "test": test, "num_scenarios": n, "seeds": [a.shape[0], b.shape[0]],
    }


def verdict(ci: tuple[float, float] | list[float], *, direction: int = 1) -> Verdict:
    """``supported`` when the interval excludes 0 on the claimed side (``direction`` +1: the claim
    is that the quantity is positive, −1: negative), ``contradicted`` when it excludes 0 on the other
    side, ``unresolved`` otherwise (or when it is not finite)."""
    lo, hi = float(ci[0]), float(ci[1])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "unresolved"
    if lo > 0:
        return "supported" if direction > 0 else "contradicted"
    if hi < 0:
        return "supported" if direction < 0 else "contradicted"
    return "unresolved"


# ---------------------------------------------------------------------------- power
def _z(p: float) -> float:
    return NormalDist().inv_cdf(p)


def minimum_detectable_effect(se: float, *, alpha: float = 0.05, power: float = 0.8) -> float:
    """``(z_{1−α/2} + z_{power}) · se``: the smallest true effect a two-sided level-``α`` test of an
    estimate with standard error ``se`` detects with probability ``power`` (normal approximation)."""
    return (_z(1 - alpha / 2) + _z(power)) * se


def connor_sample_size(delta: float, discordance: float, *, alpha: float = 0.05, power: float = 0.8) -> float:
    """Connor (1987): scenarios needed to detect a paired difference of proportions ``delta`` with
    discordance ``ψ``: ``(z_{1−α/2} √ψ + z_{power} √(ψ − δ²))² / δ²``."""
    if not (delta != 0 and delta * delta <= discordance <= 1):
        raise ValueError(f"need 0 < δ² <= ψ <= 1, got δ={delta}, ψ={discordance}")
    za, zb = _z(1 - alpha / 2), _z(power)
    return (za * math.sqrt(discordance) + zb * math.sqrt(discordance - delta * delta)) ** 2 / delta ** 2


def mde_paired_binary(n: float, discordance: float, *, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest difference of proportions ``δ`` that ``n`` paired binary outcomes with
    discordance ``ψ`` detect (Connor's formula solved for ``δ`` by bisection)."""
    if n <= 0 or not 0 < discordance <= 1:
        raise ValueError(f"need n > 0 and 0 < ψ <= 1, got n={n}, ψ={discordance}")
    lo, hi = 1e-12, math.sqrt(discordance)
    if connor_sample_size(hi, discordance, alpha=alpha, power=power) > n:
        return hi
    for _ in range(200):  # n(δ) decreases in δ
        mid = (lo + hi) / 2
        if connor_sample_size(mid, discordance, alpha=alpha, power=power) > n:
            lo = mid
        else:
            hi = mid
    return hi


def mde_reduction_pct(num_scenarios: int, *, baseline_rate: float, discordance: float, seeds: int = 1,
                      seed_sd: float = 0.0, alpha: float = 0.05, power: float = 0.8) -> float:
    """A-priori minimum detectable relative reduction (%) of a rate (e.g. collisions) between two
    groups of ``seeds`` runs on the same ``num_scenarios`` scenarios.

    The standard error of the difference combines the scenario sampling of paired binary outcomes,
    ``√(ψ / N)`` (not reduced by more seeds: they share the scenarios), and the seed-to-seed spread
    ``seed_sd`` of the per-seed difference (a rate, e.g. 0.04), ``seed_sd / √seeds``.
    """
    se = math.sqrt(discordance / num_scenarios + (seed_sd ** 2) / max(seeds, 1))
    return 100.0 * minimum_detectable_effect(se, alpha=alpha, power=power) / baseline_rate


def measured_mde_pct(baseline, model, *, n_boot: int = N_BOOT, seed: int = 0, alpha: float = 0.05,
                     power: float = 0.8) -> float:
    """Minimum detectable relative reduction (%) of this run: ``(z_{1−α/2} + z_{power})`` times the
    two-level bootstrap standard error of its measured relative reduction (seed and scenario variance)."""
    a, b = _as_2d(baseline), _as_2d(model)
    ma, mb = _group_replicates([a, b], n_boot, np.random.default_rng(seed))
    with np.errstate(divide="ignore", invalid="ignore"):
        red = np.where(ma != 0, 100.0 * (ma - mb) / ma, np.nan)
    red = red[np.isfinite(red)]
    if red.size < 2:
        return math.nan
    return minimum_detectable_effect(float(red.std(ddof=1)), alpha=alpha, power=power)


__all__ = ["CI_LEVEL", "N_BOOT", "bootstrap_ci", "connor_sample_size", "interval", "paired_replicates", "seed_inflation", "mcnemar_exact", "mde_paired_binary",
           "mde_reduction_pct", "measured_mde_pct", "minimum_detectable_effect", "paired_comparison",
           "reduction_pct", "sign_flip_test", "verdict"]
