"""Rank tests and effect sizes for comparing conditions, on plain numbers.

Conventions (docs/architecture.md, "Data and statistics conventions"), stated once here and
repeated in every report:

* Kruskal-Wallis across conditions: ``scipy.stats.kruskal`` (tie-corrected H, chi-square p).
  Effect size epsilon-squared ``eps2 = H / (n - 1)`` (Tomczak & Tomczak 2014), n = trials.
* Pairwise Wilcoxon rank-sum, two-sided, for every pair of conditions. Default
  ``"mannwhitney"``: the Mann-Whitney U normal approximation *with* tie correction and without
  continuity correction (``scipy.stats.mannwhitneyu(method="asymptotic",
  use_continuity=False)``) -- with no ties it equals ``scipy.stats.ranksums``. ``"ranksums"``:
  ``scipy.stats.ranksums``, no tie correction, as the paper used. Holm correction over the
  pairs of each measure.
* Rank-biserial correlation of a pair (A, B): ``r = 2 U_A / (n_A n_B) - 1
  = P(A > B) - P(A < B)``, ties counting half; positive when A's values tend to be higher.
* Per-participant check: Friedman test over participant x condition means (tie-corrected Q,
  Kendall's ``W = Q / (n (k - 1))``) and Wilcoxon signed-rank pairs (``scipy.stats.wilcoxon``,
  zero differences dropped, ``method="auto"``: exact, or exhaustive permutation with ties, for
  small n), Holm-corrected, with the matched-pairs rank-biserial ``(T+ - T-) / (T+ + T-)`` of
  ``d = A - B``: positive when A is higher.
* Rates: Wilson score interval.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import pandas as pd
from scipy import stats as sps

from analysis.errors import ConfigError

PairTest = Literal["mannwhitney", "ranksums"]
PAIR_TESTS: tuple[str, ...] = ("mannwhitney", "ranksums")

#: How each pairwise test is described in the outputs.
PAIR_TEST_DESCRIPTIONS: Mapping[str, str] = {
    "mannwhitney": (
        "two-sided Wilcoxon rank-sum as Mann-Whitney U, normal approximation with tie "
        "correction, no continuity correction (scipy.stats.mannwhitneyu, method='asymptotic')"
    ),
    "ranksums": (
        "two-sided Wilcoxon rank-sum, normal approximation without tie correction "
        "(scipy.stats.ranksums, as in the paper)"
    ),
}

RANK_BISERIAL_CONVENTION = (
    "rank-biserial r = 2*U_A/(n_A*n_B) - 1 = P(A > B) - P(A < B) (ties count half); "
    "r > 0 means A's values tend to be higher than B's"
)
SIGNED_RANK_CONVENTION = (
    "matched-pairs rank-biserial r = (T+ - T-)/(T+ + T-) of d = A - B over participants; "
    "r > 0 means A is higher"
)
EPSILON_SQ_DEFINITION = "epsilon-squared = H/(n - 1), n = number of trials"
CI_DESCRIPTION = "Wilson score interval"


def _records(obj: Any) -> dict[str, Any]:
    return asdict(obj)


@dataclass(frozen=True)
class KruskalResult:
    """Kruskal-Wallis across conditions for one measure (``testable`` False: H, p are NaN)."""

    task: str
    measure: str
    H: float
    df: int
    p: float
    significant: bool
    n_trials: int
    n_participants: int | None
    n_conditions: int
    epsilon_sq: float
    testable: bool
    note: str = ""

    def to_record(self) -> dict[str, Any]:
        """A flat dict for the JSON and CSV outputs."""
        return _records(self)


@dataclass(frozen=True)
class PairResult:
    """Rank-sum comparison of two conditions; ``U`` is U of A, ``z`` the test's z statistic."""

    task: str
    measure: str
    a: str
    b: str
    n_a: int
    n_b: int
    U: float
    z: float
    p: float
    p_holm: float
    significant: bool
    rank_biserial: float
    test: str
    testable: bool
    note: str = ""

    def to_record(self) -> dict[str, Any]:
        """A flat dict for the JSON and CSV outputs."""
        return _records(self)


@dataclass(frozen=True)
class FriedmanResult:
    """Friedman test over participant x condition means for one measure."""

    task: str
    measure: str
    Q: float
    df: int
    p: float
    significant: bool
    kendall_w: float
    n_participants: int
    n_excluded: int
    n_conditions: int
    testable: bool
    note: str = ""

    def to_record(self) -> dict[str, Any]:
        """A flat dict for the JSON and CSV outputs."""
        return _records(self)


@dataclass(frozen=True)
class SignedRankResult:
    """Wilcoxon signed-rank on participant means of conditions A and B (paired by participant).

    ``n`` counts participants with both conditions; ``W`` is scipy's statistic (the smaller of
    T+ and T-), ``T_plus`` the rank sum of positive differences A - B.
    """

    task: str
    measure: str
    a: str
    b: str
    n: int
    W: float
    T_plus: float
    p: float
    p_holm: float
    significant: bool
    rank_biserial: float
    testable: bool
    note: str = ""

    def to_record(self) -> dict[str, Any]:
        """A flat dict for the JSON and CSV outputs."""
        return _records(self)


class GroupComparison(NamedTuple):
    """The result of :func:`compare_groups`: unpacks as ``kruskal, pairwise``."""

    kruskal: KruskalResult
    pairwise: list[PairResult]


def check_alpha(alpha: float) -> float:
    """Return alpha if it lies strictly between 0 and 1, else raise :class:`ConfigError`."""
    if not isinstance(alpha, int | float) or not 0.0 < float(alpha) < 1.0:
        raise ConfigError(f"alpha must be between 0 and 1 (exclusive), got {alpha!r}")
    return float(alpha)


def check_test(test: str) -> PairTest:
    """Return the pairwise test name if known, else raise :class:`ConfigError`."""
    if test not in PAIR_TESTS:
        raise ConfigError(f"unknown pairwise test {test!r}; choose one of {', '.join(PAIR_TESTS)}")
    return test  # type: ignore[return-value]


def _clean(values: Sequence[float] | np.ndarray | pd.Series) -> np.ndarray:
    array = np.asarray(values, dtype=float).ravel()
    return array[np.isfinite(array)]


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values, in input order; NaN entries stay NaN and do not count.

    Step-down: the i-th smallest of m p-values is multiplied by m - i + 1, then a running
    maximum keeps the adjusted values monotone, capped at 1.
    """
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    valid = np.flatnonzero(np.isfinite(p))
    m = len(valid)
    if m == 0:
        return out
    order = valid[np.argsort(p[valid], kind="stable")]
    running = 0.0
    for i, idx in enumerate(order):
        running = max(running, min(1.0, (m - i) * p[idx]))
        out[idx] = running
    return out


def epsilon_squared(h: float, n: int) -> float:
    """Epsilon-squared effect size of a Kruskal-Wallis H over n observations: H / (n - 1)."""
    if n < 2 or not math.isfinite(h):
        return math.nan
    return float(h) / (n - 1)


def u_statistic(a: Sequence[float], b: Sequence[float]) -> float:
    """Mann-Whitney U of sample A (midranks, so ties count half)."""
    x, y = _clean(a), _clean(b)
    ranks = sps.rankdata(np.concatenate([x, y]))
    return float(ranks[: len(x)].sum() - len(x) * (len(x) + 1) / 2)


def rank_biserial(a: Sequence[float], b: Sequence[float]) -> float:
    """Rank-biserial correlation 2 U_A / (n_A n_B) - 1; positive when A tends to be higher."""
    x, y = _clean(a), _clean(b)
    if len(x) == 0 or len(y) == 0:
        return math.nan
    return 2.0 * u_statistic(x, y) / (len(x) * len(y)) - 1.0


def rank_sum_test(
    a: Sequence[float], b: Sequence[float], test: PairTest = "mannwhitney"
) -> tuple[float, float, float]:
    """Two-sided rank-sum test of A vs B: ``(U_A, z, p)``; see the module doc for the forms."""
    check_test(test)
    x, y = _clean(a), _clean(b)
    n1, n2 = len(x), len(y)
    if n1 == 0 or n2 == 0:
        return math.nan, math.nan, math.nan
    u = u_statistic(x, y)
    if test == "ranksums":
        z, p = sps.ranksums(x, y)
        return u, float(z), float(p)
    n = n1 + n2
    _, counts = np.unique(np.concatenate([x, y]), return_counts=True)
    tie_term = float(np.sum(counts**3 - counts)) / (n * (n - 1))
    var = n1 * n2 / 12.0 * ((n + 1) - tie_term)
    if var <= 0:
        return u, math.nan, math.nan
    z = (u - n1 * n2 / 2.0) / math.sqrt(var)
    p = float(sps.mannwhitneyu(x, y, method="asymptotic", use_continuity=False).pvalue)
    return u, z, p


def kruskal_wallis(
    groups: Mapping[str, Sequence[float]],
    *,
    alpha: float = 0.01,
    task: str = "",
    measure: str = "",
    n_participants: int | None = None,
) -> KruskalResult:
    """Kruskal-Wallis across the groups with data; not testable (not an error) when fewer than
    two groups have data or every value is equal."""
    check_alpha(alpha)
    cleaned = {name: _clean(values) for name, values in groups.items()}
    used = {name: values for name, values in cleaned.items() if len(values)}
    empty = [name for name, values in cleaned.items() if not len(values)]
    n = int(sum(len(v) for v in used.values()))
    notes = [f"no data for {', '.join(empty)}"] if empty else []

    def untestable(reason: str) -> KruskalResult:
        return KruskalResult(
            task,
            measure,
            math.nan,
            max(len(used) - 1, 0),
            math.nan,
            False,
            n,
            n_participants,
            len(used),
            math.nan,
            False,
            "; ".join([f"not testable: {reason}", *notes]),
        )

    if len(used) < 2:
        return untestable(f"{len(used)} condition{'s' if len(used) != 1 else ''} with data")
    pooled = np.concatenate(list(used.values()))
    if np.all(pooled == pooled[0]):
        return untestable("all values are equal")
    h, p = sps.kruskal(*used.values())
    return KruskalResult(
        task=task,
        measure=measure,
        H=float(h),
        df=len(used) - 1,
        p=float(p),
        significant=bool(p < alpha),
        n_trials=n,
        n_participants=n_participants,
        n_conditions=len(used),
        epsilon_sq=epsilon_squared(float(h), n),
        testable=True,
        note="; ".join(notes),
    )


def pairwise_rank_sums(
    groups: Mapping[str, Sequence[float]],
    *,
    test: PairTest = "mannwhitney",
    alpha: float = 0.01,
    task: str = "",
    measure: str = "",
) -> list[PairResult]:
    """Every pair of groups (in the mapping's order) by a rank-sum test, Holm over the pairs."""
    check_test(test)
    check_alpha(alpha)
    cleaned = {name: _clean(values) for name, values in groups.items()}
    raw: list[tuple[str, str, int, int, float, float, float, float, str]] = []
    for a, b in itertools.combinations(cleaned, 2):
        x, y = cleaned[a], cleaned[b]
        note = ""
        if not len(x) or not len(y):
            missing = " and ".join(name for name, v in ((a, x), (b, y)) if not len(v))
            u = z = p = r = math.nan
            note = f"not testable: no data for {missing}"
        elif np.all(np.concatenate([x, y]) == x[0]):
            u, z, p, r = u_statistic(x, y), math.nan, math.nan, 0.0
            note = "not testable: all values are equal"
        else:
            u, z, p = rank_sum_test(x, y, test)
            r = rank_biserial(x, y)
        raw.append((a, b, len(x), len(y), u, z, p, r, note))
    adjusted = holm([row[6] for row in raw])
    results = []
    for (a, b, n_a, n_b, u, z, p, r, note), p_adj in zip(raw, adjusted, strict=True):
        results.append(
            PairResult(
                task=task,
                measure=measure,
                a=a,
                b=b,
                n_a=n_a,
                n_b=n_b,
                U=u,
                z=z,
                p=p,
                p_holm=float(p_adj),
                significant=bool(np.isfinite(p_adj) and p_adj < alpha),
                rank_biserial=r,
                test=test,
                testable=not note,
                note=note,
            )
        )
    return results


def compare_groups(
    groups: Mapping[str, Sequence[float]],
    test: PairTest = "mannwhitney",
    *,
    alpha: float = 0.01,
    task: str = "",
    measure: str = "",
    n_participants: int | None = None,
) -> GroupComparison:
    """Kruskal-Wallis over all groups plus Holm-corrected pairwise rank-sum tests.

    The entry point for any "condition -> values" comparison, e.g. the intersection evaluation's
    10 per-repeat success rates per condition:
    ``kw, pairs = compare_groups({"No Copilot": rates0, "DiSCo": rates1}, test="ranksums")``.
    """
    if not isinstance(groups, Mapping) or not groups:
        raise ConfigError("compare_groups needs a non-empty mapping of group name -> values")
    kruskal = kruskal_wallis(
        groups, alpha=alpha, task=task, measure=measure, n_participants=n_participants
    )
    pairs = pairwise_rank_sums(groups, test=test, alpha=alpha, task=task, measure=measure)
    return GroupComparison(kruskal, pairs)


def friedman(
    means: pd.DataFrame, *, alpha: float = 0.01, task: str = "", measure: str = ""
) -> FriedmanResult:
    """Friedman test on a participants x conditions table of means (complete rows only).

    Ranks within each participant (midranks), ``Q = (12/(n k (k+1)) sum R_j^2 - 3 n (k+1)) / C``
    with the tie correction ``C = 1 - sum(t^3 - t) / (n k (k^2 - 1))``, p from chi-square with
    k - 1 degrees of freedom; Kendall's ``W = Q / (n (k - 1))``.
    """
    check_alpha(alpha)
    k = means.shape[1]
    complete = means.dropna(axis=0, how="any")
    n = len(complete)
    n_excluded = int(means.dropna(axis=0, how="all").shape[0] - n)

    def untestable(reason: str) -> FriedmanResult:
        return FriedmanResult(
            task,
            measure,
            math.nan,
            max(k - 1, 0),
            math.nan,
            False,
            math.nan,
            n,
            n_excluded,
            k,
            False,
            f"not testable: {reason}",
        )

    if k < 2:
        return untestable(f"{k} condition{'s' if k != 1 else ''}")
    if n < 2:
        return untestable(f"{n} participant{'s' if n != 1 else ''} with every condition")
    values = complete.to_numpy(dtype=float)
    ranks = np.apply_along_axis(sps.rankdata, 1, values)
    ties = 0.0
    for row in values:
        _, counts = np.unique(row, return_counts=True)
        ties += float(np.sum(counts**3 - counts))
    correction = 1.0 - ties / (n * k * (k * k - 1))
    if correction <= 0:
        return untestable("all conditions are equal within every participant")
    rank_sums = ranks.sum(axis=0)
    q0 = 12.0 / (n * k * (k + 1)) * float(np.sum(rank_sums**2)) - 3.0 * n * (k + 1)
    q = q0 / correction
    p = float(sps.chi2.sf(q, k - 1))
    return FriedmanResult(
        task=task,
        measure=measure,
        Q=q,
        df=k - 1,
        p=p,
        significant=bool(p < alpha),
        kendall_w=q / (n * (k - 1)),
        n_participants=n,
        n_excluded=n_excluded,
        n_conditions=k,
        testable=True,
    )


def signed_rank_pairs(
    means: pd.DataFrame, *, alpha: float = 0.01, task: str = "", measure: str = ""
) -> list[SignedRankResult]:
    """Wilcoxon signed-rank for every pair of columns of a participants x conditions table.

    Each pair uses the participants that have both conditions; Holm over the pairs.
    """
    check_alpha(alpha)
    raw = []
    for a, b in itertools.combinations(list(means.columns), 2):
        pair = means[[a, b]].dropna()
        d = pair[a].to_numpy(dtype=float) - pair[b].to_numpy(dtype=float)
        nonzero = d[d != 0]
        w = t_plus = p = r = math.nan
        note = ""
        if len(pair) == 0:
            note = "not testable: no participant has both conditions"
        elif len(nonzero) == 0:
            note, r = "not testable: every participant's difference is zero", 0.0
        else:
            ranks = sps.rankdata(np.abs(nonzero))
            t_plus = float(ranks[nonzero > 0].sum())
            t_minus = float(ranks[nonzero < 0].sum())
            r = (t_plus - t_minus) / (t_plus + t_minus)
            res = sps.wilcoxon(
                pair[a].to_numpy(float),
                pair[b].to_numpy(float),
                zero_method="wilcox",
                method="auto",
            )
            w, p = float(res.statistic), float(res.pvalue)
        raw.append((str(a), str(b), len(pair), w, t_plus, p, r, note))
    adjusted = holm([row[5] for row in raw])
    return [
        SignedRankResult(
            task=task,
            measure=measure,
            a=a,
            b=b,
            n=n,
            W=w,
            T_plus=t_plus,
            p=p,
            p_holm=float(p_adj),
            significant=bool(np.isfinite(p_adj) and p_adj < alpha),
            rank_biserial=r,
            testable=not note,
            note=note,
        )
        for (a, b, n, w, t_plus, p, r, note), p_adj in zip(raw, adjusted, strict=True)
    ]


def wilson_interval(successes: float, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``successes / n`` (NaN, NaN when n = 0)."""
    if not 0.0 < level < 1.0:
        raise ConfigError(f"confidence level must be between 0 and 1, got {level!r}")
    if n <= 0:
        return math.nan, math.nan
    z = float(sps.norm.ppf(0.5 + level / 2.0))
    phat = successes / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n))
    low = 0.0 if successes <= 0 else max(0.0, centre - half)
    high = 1.0 if successes >= n else min(1.0, centre + half)
    return low, high
