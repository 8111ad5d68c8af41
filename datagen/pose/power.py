"""What scale would decide an ordering: the variance of a paired difference split into test instances
and training seeds, and the instances or seeds at which a difference of the observed size is decided.

Model of a per-instance value (percent) of variant X, seed s, instance i:
    x = mu_X + u_Xi + v_Xs + e_Xsi
u: how hard instance i is for X (paired: A and B share the instance, only u_A - u_B matters),
v: the seed's effect on the whole model (var sv2), e: seed-instance interaction (var se2).
The study's difference D = mean(a) - mean(b) then has
    Var D = (su2 + seA2 / Sa + seB2 / Sb) / n + svA2 / Sa + svB2 / Sb
with su2 = var(u_A - u_B). The first term shrinks with more test instances (cheap: renders), the second
only with more seeds (each one a trained model). The components come from a two-way ANOVA of each
variant's (seeds x instances) matrix and the variance of the seed-averaged paired differences.

Matched seeds: the study trains seed s of every dataset from the same initial weights, with the same
samples in the same order and the same augmentation draws, so v_Xs = v_s + w_Xs and the shared v_s
cancels in a - b of the same seed (common random numbers). The difference d = a - b, seed by seed, is
then one (seeds x instances) matrix of its own: its two-way ANOVA gives the seed effect of the
difference (var(w_A - w_B)) and its interaction, stored as svA and seA with svB = seB = 0, so that
`parts` and everything built on it read the same.
Normal approximation (z = 1.96); the report's CIs are the bootstrap's, which agree at these sizes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054
MAX_SEEDS = 1000            # beyond this a "seeds needed" figure says nothing a user can act on
SCALE_SEARCH_SEEDS = 100    # cheapest_scale looks at MIN_SEEDS..this many seeds per variant
MIN_SEEDS = 2               # the fewest a deciding study may have: one seed leaves the seed part out of its own CI


def seed_components(x: np.ndarray) -> tuple[float | None, float | None]:
    """(sv2, se2) of one variant's (seeds, instances) matrix: variance of the seed effect and of the
    seed-instance interaction (None, None with a single seed: not estimable)."""
    x = np.atleast_2d(np.asarray(x, float))
    S, n = x.shape
    if S < 2 or n < 2:
        return None, None
    r, c, g = x.mean(1, keepdims=True), x.mean(0, keepdims=True), x.mean()
    ms_seed = n * ((r - g) ** 2).sum() / (S - 1)
    ms_res = ((x - r - c + g) ** 2).sum() / ((S - 1) * (n - 1))
    return max(0.0, (ms_seed - ms_res) / n), float(ms_res)


@dataclass
class Components:
    """Variance components of a paired difference (points^2): su2 the paired instance term, sv*/se* each
    variant's seed effect and seed-instance interaction (matched: svA, seA those of the seed-by-seed
    difference, svB = seB = 0)."""
    su2: float
    svA: float
    seA: float
    svB: float
    seB: float
    matched: bool = False

    def parts(self, n: float, sa: float, sb: float) -> tuple[float, float]:
        """(instance part, seed part) of Var(diff) at n instances and sa, sb seeds."""
        return (self.su2 + self.seA / sa + self.seB / sb) / n, self.svA / sa + self.svB / sb

    def need_instances(self, target: float, sa: int, sb: int) -> int | None:
        """Instances at which Var(diff) falls below `target` at these seeds (None: the seed part alone exceeds it)."""
        vi1, vs = self.parts(1, sa, sb)
        return max(2, math.ceil(vi1 / (target - vs))) if target > vs else None

    def need_seeds(self, target: float, n: int) -> int | None:
        """Seeds per variant at which Var(diff) falls below `target` at n instances."""
        if target <= self.su2 / n:
            return None
        s = math.ceil((self.seA / n + self.svA + self.seB / n + self.svB) / (target - self.su2 / n))
        return max(MIN_SEEDS, s) if s <= MAX_SEEDS else None  # one seed cannot measure its own seed part


@dataclass
class Scale:
    """A study scale that decides an ordering, and what it costs."""
    instances: int
    seeds: int        # per variant, the same for every variant trained with several
    seconds: float    # estimated: fixed_s + instances x instance_s + seeds x seed_s

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def cheapest_scale(c: Components, target: float, instance_s: float, seed_s: float,
                   max_seeds: int = SCALE_SEARCH_SEEDS, fixed_s: float = 0.0, min_seeds: int = MIN_SEEDS) -> Scale | None:
    """The cheapest (test instances, seeds) at which Var(diff) falls to `target`, both variants with the
    same seeds: each seed costs `seed_s` (the study's models of one seed), each test instance `instance_s`
    (its render and every model's prediction), and the rest of the study `fixed_s`. Seeds beyond
    max_seeds are not searched (None: no scale up to it decides), nor under min_seeds: a study of one
    seed cannot measure the seed part its own CI would then leave out. A plain scan is exact and cheap."""
    if target <= 0:
        return None
    best = None
    for S in range(min_seeds, max_seeds + 1):
        n = c.need_instances(target, S, S)
        if n is None:
            continue
        cost = fixed_s + n * instance_s + S * seed_s
        if best is None or cost < best.seconds:
            best = Scale(n, S, float(cost))
    return best


def components(a: np.ndarray, b: np.ndarray,
               seed_var: tuple[tuple[float, float] | None, tuple[float, float] | None] = (None, None),
               matched: bool = False) -> tuple[Components, str]:
    """The components of a - b, and where the seed terms came from: 'estimated' (both variants' own
    seeds), 'borrowed' (a one-seed variant took seed_var's (sv2, se2), e.g. the mean of the study's other
    variants) or 'unknown' (a one-seed variant with nothing to borrow: taken as 0, so the scale needed
    is a lower bound). matched: row s of a and of b share their training seed (module docstring)."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    if matched:
        if a.shape != b.shape or len(a) < 2:
            raise ValueError(f"matched seeds need the same seeds (at least 2) for both variants, got {a.shape} and {b.shape}")
        d = a - b
        sv2, se2 = seed_components(d)
        su2 = max(0.0, float(d.mean(0).var(ddof=1)) - se2 / len(d))
        return Components(su2, sv2, se2, 0.0, 0.0, True), "estimated"
    comps, source = [], "estimated"
    for x, fallback in ((a, seed_var[0]), (b, seed_var[1])):
        sv2, se2 = seed_components(x)
        if sv2 is None:
            if fallback is None:
                source, (sv2, se2) = "unknown", (0.0, 0.0)
            else:
                source, (sv2, se2) = ("borrowed" if source != "unknown" else source), fallback
        comps.append((sv2, se2))
    (svA, seA), (svB, seB) = comps
    d = a.mean(0) - b.mean(0)
    su2 = max(0.0, (float(d.var(ddof=1)) if d.size > 1 else 0.0) - seA / len(a) - seB / len(b))
    return Components(su2, svA, seA, svB, seB), source


def decision_variance(diff: float, relation: str = ">", margin: float = 5.0) -> float:
    """The largest Var(diff) at which a difference of this size is decided: the 95 % CI excludes 0
    ('>'), or lies within +-margin ('~'). 0 when nothing decides it (no difference, or one beyond the margin)."""
    if relation == ">":
        half = abs(diff) / Z95
    elif relation == "~":
        half = (margin - abs(diff)) / Z95
    else:
        raise ValueError(relation)
    return half * half if half > 0 else 0.0


@dataclass
class Power:
    diff: float                 # mean(A) - mean(B), points
    se: float                   # its standard error at this scale
    var_instances: float        # the part of Var(diff) from test instances (points^2)
    var_seeds: float            # the part from training seeds
    instances: int
    seeds: tuple[int, int]
    need_instances: int | None  # at these seeds: test instances that decide it (None: no number does)
    need_seeds: int | None      # at these instances: seeds per variant that decide it (None: no number does)
    seed_part: str              # estimated | borrowed | unknown (see components)
    decidable: bool             # False: no scale decides it (no difference for '>', one beyond the margin for '~')
    components: dict | None = None  # Components' fields: what cheapest_scale needs
    target: float = 0.0         # the Var(diff) that decides it (decision_variance)
    matched: bool = False       # seeds matched (components)

    def as_dict(self) -> dict:
        return dict(self.__dict__, seeds=list(self.seeds))


def power(a: np.ndarray, b: np.ndarray, relation: str = ">", margin: float = 5.0,
          seed_var: tuple[tuple[float, float] | None, tuple[float, float] | None] = (None, None),
          matched: bool = False) -> Power:
    """a, b: (seeds, instances) per-instance values of two variants on the same instances (rows matched
    by seed when `matched`)."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    (Sa, n), Sb = a.shape, b.shape[0]
    c, source = components(a, b, seed_var, matched)
    diff = float(a.mean() - b.mean())
    vi, vs = c.parts(n, Sa, Sb)
    target = decision_variance(diff, relation, margin)
    need_n = c.need_instances(target, Sa, Sb) if target > 0 else None
    need_s = c.need_seeds(target, n) if target > 0 else None
    return Power(diff, math.sqrt(vi + vs), vi, vs, n, (Sa, Sb), need_n, need_s, source, target > 0,
                 dict(c.__dict__), target, matched)
