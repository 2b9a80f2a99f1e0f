"""Independent reference implementation of two confidence sequences (CS) for the
mean of outcomes in [0, 1], written from the mathematics of

    I. Waudby-Smith and A. Ramdas, "Estimating means of bounded random variables
    by betting", JRSS-B 86(1), 2024 (arXiv:2010.09686).

It exists to cross-check another implementation on the same outcome streams, so
every operation is spelled out in a fixed order (sequential cumulative sums and
products, in float64) rather than in whatever form is fastest.

Usage
-----
    python3 confseq.py < in.json > out.json
    python3 confseq.py --self-check

Input : {"streams": [{"sequence": "empirical-bernstein" | "betting",
                      "confidence": 0.9, "x": [x_1, ..., x_T]}, ...]}
Output: {"intervals": [{"lo": [l_1, ..., l_T], "hi": [u_1, ..., u_T]}, ...]}
with alpha = 1.0 - confidence.

Shared estimates (predictable plug-in with one fake observation, paper eq. for
Theorem 2):

    mu_hat_t     = (1/2 + sum_{i<=t} x_i) / (t + 1),              mu_hat_0 = 1/2
    sigma2_hat_t = (1/4 + sum_{i<=t} (x_i - mu_hat_i)^2) / (t + 1), sigma2_hat_0 = 1/4
    lam_t        = sqrt(2 log(2/alpha) / (sigma2_hat_{t-1} t log(1 + t)))

1. "empirical-bernstein": the predictable plug-in empirical-Bernstein CS
   (PrPl-EB, Theorem 2), two-sided, truncation c = 1/2:

    lam_t^EB = min(lam_t, 1/2)
    v_t      = 4 (x_t - mu_hat_{t-1})^2,   psi(l) = (-log(1 - l) - l) / 4
    C_t      = [center_t -/+ radius_t],
    center_t = sum lam_i^EB x_i / sum lam_i^EB
    radius_t = (log(2/alpha) + sum v_i psi(lam_i^EB)) / sum lam_i^EB

   reported as the running intersection of C_1..C_t within [0, 1]; if the
   intersection crosses (lo > hi) both ends are replaced by their midpoint and
   the recursion continues from that point.

2. "betting": the hedged capital process (Section 4, "hedged capital", with
   predictable plug-in bets truncated at c/m resp. c/(1-m), c = 1/2, theta = 1/2)
   evaluated on the grid m_j = (j + 0.5)/2000, j = 0..1999:

    K+_t(m) = prod_{i<=t} (1 + min(lam_i, c/m)     (x_i - m))
    K-_t(m) = prod_{i<=t} (1 - min(lam_i, c/(1-m)) (x_i - m))
    m rejected at t  iff  theta K+_t(m) >= 1/alpha  or  (1 - theta) K-_t(m) >= 1/alpha
                     (i.e. max{theta K+, (1-theta) K-} >= 1/alpha)

   Every factor of K+ is non-increasing in m and every factor of K- non-decreasing,
   so a candidate first rejected by K+ lies below the exact CS, one rejected by K-
   above it. The interval runs from the largest candidate rejected by K+ (or 0) to
   the smallest rejected by K- (or 1). When no candidate is left, the bracket is
   refined: 64 candidates lo + (hi - lo) (k + 0.5) / 64 replay x_1..x_t from
   capital 1 (the same arithmetic, in the same order) and the CS goes on with those
   never rejected; again while none is left, until the bracket is under 1e-9. A
   candidate rejected by K+ and K- at once means the exact CS is empty: the
   interval then stays the last bracket for ever after, as the reference
   implementation (confseq) returns it.

Only numpy is used.
"""

import json
import sys

import numpy as np

GRID_SIZE = 2000
REFINE = 64
REFINE_FLOOR = 1e-9
C_TRUNC = 0.5
THETA = 0.5


def plug_in_estimates(x, alpha):
    """Return (mu_hat[0..T], sigma2_hat[0..T], lam[1..T] as array of length T)."""
    x = np.asarray(x, dtype=np.float64)
    T = x.shape[0]
    t = np.arange(1, T + 1, dtype=np.float64)

    mu_hat = np.empty(T + 1)
    mu_hat[0] = 0.5
    mu_hat[1:] = (0.5 + np.cumsum(x)) / (t + 1.0)

    sigma2_hat = np.empty(T + 1)
    sigma2_hat[0] = 0.25
    sq = (x - mu_hat[1:]) ** 2  # uses mu_hat_i, the mean including x_i
    sigma2_hat[1:] = (0.25 + np.cumsum(sq)) / (t + 1.0)

    log_term = np.log(2.0 / alpha)
    lam = np.sqrt(2.0 * log_term / (sigma2_hat[:-1] * t * np.log(1.0 + t)))
    return mu_hat, sigma2_hat, lam


def empirical_bernstein(x, alpha):
    """PrPl-EB CS (Theorem 2), running intersection with midpoint collapse."""
    x = np.asarray(x, dtype=np.float64)
    T = x.shape[0]
    mu_hat, _, lam = plug_in_estimates(x, alpha)

    lam_eb = np.minimum(lam, 0.5)
    v = 4.0 * (x - mu_hat[:-1]) ** 2
    psi = (-np.log(1.0 - lam_eb) - lam_eb) / 4.0

    sum_lam = np.cumsum(lam_eb)
    center = np.cumsum(lam_eb * x) / sum_lam
    radius = (np.log(2.0 / alpha) + np.cumsum(v * psi)) / sum_lam
    raw_lo = center - radius
    raw_hi = center + radius

    lo_out = np.empty(T)
    hi_out = np.empty(T)
    lo, hi = 0.0, 1.0
    for i in range(T):
        lo = min(max(lo, float(raw_lo[i])), 1.0)
        hi = max(min(hi, float(raw_hi[i])), 0.0)
        if lo > hi:
            mid = 0.5 * (lo + hi)
            lo = hi = mid
        lo_out[i] = lo
        hi_out[i] = hi
    return lo_out, hi_out


class _Candidates:
    """Candidate means with their truncations and capitals K+ and K-."""

    def __init__(self, m):
        self.m = np.asarray(m, dtype=np.float64)
        self.cap_plus = C_TRUNC / self.m
        self.cap_minus = C_TRUNC / (1.0 - self.m)
        self.k_plus = np.ones_like(self.m)
        self.k_minus = np.ones_like(self.m)

    def bet(self, a, b, x, lam):
        d = x - self.m[a:b]
        self.k_plus[a:b] *= 1.0 + np.minimum(lam, self.cap_plus[a:b]) * d
        self.k_minus[a:b] *= 1.0 - np.minimum(lam, self.cap_minus[a:b]) * d


class _Betting:
    """One betting CS, outcome by outcome (see the module docstring)."""

    def __init__(self, alpha, lam):
        self.inv_alpha = 1.0 / alpha
        self.lam = lam
        self.c = _Candidates((np.arange(GRID_SIZE, dtype=np.float64) + 0.5) / GRID_SIZE)
        self.a, self.b = 0, GRID_SIZE  # the candidates not yet rejected: a..b-1
        self.lo, self.hi = 0.0, 1.0
        self.exhausted = False

    def _side(self, j):
        plus = THETA * self.c.k_plus[j] >= self.inv_alpha
        minus = (1.0 - THETA) * self.c.k_minus[j] >= self.inv_alpha
        if plus and minus:
            return "both"
        return "below" if plus else ("above" if minus else None)

    def _reject(self, j, side):
        if side == "below":
            self.lo = max(self.lo, float(self.c.m[j]))
        elif side == "above":
            self.hi = min(self.hi, float(self.c.m[j]))
        else:
            self.exhausted = True

    def _drop(self):
        while self.a < self.b:
            side = self._side(self.a)
            if side is None:
                break
            self._reject(self.a, side)
            self.a += 1
        while self.a < self.b:
            side = self._side(self.b - 1)
            if side is None:
                break
            self._reject(self.b - 1, side)
            self.b -= 1

    def _refine(self, x_seen):
        lo, hi = self.lo, self.hi
        if hi - lo <= REFINE_FLOOR:
            self.exhausted = True
            return
        self.c = _Candidates([lo + (hi - lo) * ((k + 0.5) / REFINE) for k in range(REFINE)])
        self.a, self.b = 0, REFINE
        for i, xi in enumerate(x_seen):
            if self.a >= self.b or self.exhausted:
                break
            self.c.bet(self.a, self.b, float(xi), float(self.lam[i]))
            self._drop()
        if self.exhausted:
            self.lo, self.hi = lo, hi
            self.a = self.b = 0

    def push(self, t, x_seen):
        if self.exhausted:
            return self.lo, self.hi
        before = (self.lo, self.hi)
        self.c.bet(self.a, self.b, float(x_seen[t]), float(self.lam[t]))
        self._drop()
        if self.exhausted:
            self.lo, self.hi = before
            self.a = self.b = 0
        while self.a >= self.b and not self.exhausted:
            self._refine(x_seen[: t + 1])
        return self.lo, self.hi


def betting(x, alpha):
    """Hedged-capital betting CS (Section 4) on a grid of 2000 candidate means,
    refined inside the bracket whenever every candidate is rejected."""
    x = np.asarray(x, dtype=np.float64)
    T = x.shape[0]
    _, _, lam = plug_in_estimates(x, alpha)
    cs = _Betting(alpha, lam)
    lo_out = np.empty(T)
    hi_out = np.empty(T)
    for t in range(T):
        lo_out[t], hi_out[t] = cs.push(t, x)
    return lo_out, hi_out


SEQUENCES = {"empirical-bernstein": empirical_bernstein, "betting": betting}


def run_stream(stream):
    alpha = 1.0 - float(stream["confidence"])
    x = np.asarray(stream["x"], dtype=np.float64)
    if x.size and (x.min() < 0.0 or x.max() > 1.0):
        raise ValueError("outcomes must lie in [0, 1]")
    if x.size == 0:
        return {"lo": [], "hi": []}
    lo, hi = SEQUENCES[stream["sequence"]](x, alpha)
    return {"lo": [float(v) for v in lo], "hi": [float(v) for v in hi]}


def main():
    data = json.load(sys.stdin)
    out = {"intervals": [run_stream(s) for s in data["streams"]]}
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


def self_check():
    import time

    alpha = 1.0 - 0.9
    ok = True

    def check(cond, msg):
        nonlocal ok
        print(("PASS " if cond else "FAIL ") + msg)
        ok = ok and bool(cond)

    # Hand cases.
    lo, hi = betting([1.0], alpha)
    check(lo[0] == 0.0 and hi[0] == 1.0, f"betting after [1]: [{float(lo[0])!r}, {float(hi[0])!r}] == [0, 1]")
    lo, hi = betting([1.0, 1.0], alpha)
    check(lo[1] == 251.5 / 2000 and hi[1] == 1.0,
          f"betting after [1, 1]: [{float(lo[1])!r}, {float(hi[1])!r}] == [{251.5 / 2000!r}, 1.0]")
    lo, hi = empirical_bernstein([1.0], alpha)
    check(lo[0] == 0.0 and hi[0] == 1.0, f"EB after [1]: [{float(lo[0])!r}, {float(hi[0])!r}] == [0, 1]")

    # Coverage sanity.
    rng = np.random.default_rng(20240101)
    n_streams, T, p = 200, 1000, 0.3
    for name, fn in SEQUENCES.items():
        covered = 0
        w100, w1000 = [], []
        for _ in range(n_streams):
            x = (rng.random(T) < p).astype(np.float64)
            lo, hi = fn(x, alpha)
            covered += bool(np.all((lo <= p) & (p <= hi)))
            w100.append(hi[99] - lo[99])
            w1000.append(hi[999] - lo[999])
        frac = covered / n_streams
        check(frac >= 0.9, f"{name}: contains {p} at every n in {frac:.3f} of {n_streams} streams")
        print(f"     {name}: mean width n=100 {np.mean(w100):.4f}, n=1000 {np.mean(w1000):.4f}")
        # Widths should be non-increasing (running intersection).
        check(np.all(np.diff(hi - lo) <= 1e-15), f"{name}: widths non-increasing (last stream)")

    # Collapse: 100 ones then 900 zeros (no constant mean fits): EB collapses to a
    # point; betting's exact set empties and it keeps its last bracket.
    x = np.concatenate([np.ones(100), np.zeros(900)])
    lo, hi = empirical_bernstein(x, alpha)
    point = np.nonzero(lo == hi)[0]
    check(point.size > 0 and bool(np.all(lo[point[0]:] == hi[point[0]:])), "empirical-bernstein: collapses to a point")
    lo, hi = betting(x, alpha)
    check(bool(np.all(lo <= hi)) and bool(np.all(np.diff(hi - lo) <= 1e-15)), "betting: an interval, never widening")

    # A rate of 1 past the grid's emptying (n = 23,962): the interval keeps the truth
    # and narrows below a grid cell.
    lo, hi = betting(np.ones(30000), alpha)
    check(bool(np.all(hi == 1.0)) and float(hi[-1] - lo[-1]) < 0.5 / GRID_SIZE,
          f"betting on 30000 successes: [{float(lo[-1])!r}, 1]")

    # Runtime.
    x = (rng.random(1000) < 0.5).astype(np.float64)
    for name, fn in SEQUENCES.items():
        t0 = time.perf_counter()
        fn(x, alpha)
        dt = time.perf_counter() - t0
        check(dt < 1.0, f"{name}: length-1000 stream in {dt * 1000:.1f} ms")

    print("ALL PASS" if ok else "SOME CHECKS FAILED")
    return 0 if ok else 1


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--self-check":
    sys.exit(self_check())
elif __name__ == "__main__":
    main()
