"""An independent peer of flywheel_core::stats::Pairs::newcombe_interval and
flywheel_core::coverage::exact, in plain Python (no numpy), written from Newcombe
(1998, Statistics in Medicine 17:2635-2650), method 10, and the multinomial law.

Reads JSON on stdin: {"tables": [[e, f, g, h, z], ...],
"cases": [[p_base, p_other, correlation, n, z], ...]} with e = both won, f = only the
other arm, g = only the base, h = neither, and z the normal quantile of the level
(flywheel's, so that the two agree to rounding rather than to its quantile's 1e-9). Writes
{"intervals": [[lo, hi], ...], "coverage": [[newcombe, wald, no_discordant], ...]}.
"""

import json
import math
import sys
def wilson(k, n, z):
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def newcombe(e, f, g, h, z):
    n = e + f + g + h
    if n == 0:
        return -1.0, 1.0
    p1, p2 = (e + f) / n, (e + g) / n
    l1, u1 = wilson(e + f, n, z)
    l2, u2 = wilson(e + g, n, z)
    a = e * h - f * g
    margins = (e + f) * (g + h) * (e + g) * (f + h)
    if margins == 0:
        phi = 0.0
    elif a > n / 2.0:
        phi = (a - n / 2.0) / math.sqrt(margins)
    elif a >= 0:
        phi = 0.0
    else:
        phi = a / math.sqrt(margins)
    d = p1 - p2
    dl = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2.0 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    du = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2.0 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return max(-1.0, d - dl), min(1.0, d + du)


def wald(e, f, g, h, z):
    n = e + f + g + h
    if n == 0:
        return -1.0, 1.0
    d = (f - g) / n
    se = math.sqrt(max(0.0, (f + g) - (f - g) ** 2 / n)) / n
    return max(-1.0, d - z * se), min(1.0, d + z * se)


def coverage(p_base, p_other, correlation, n, z):
    both = p_base * p_other + correlation * math.sqrt(p_base * (1 - p_base) * p_other * (1 - p_other))
    probs = [max(0.0, x) for x in (both, p_other - both, p_base - both, 1 - p_base - p_other + both)]
    truth = p_other - p_base
    covered = {"newcombe": 0.0, "wald": 0.0}
    none_discordant = 0.0
    for e in range(n + 1):
        for f in range(n + 1 - e):
            for g in range(n + 1 - e - f):
                cells = (e, f, g, n - e - f - g)
                if any(c > 0 and p == 0.0 for c, p in zip(cells, probs)):
                    continue
                log_w = math.lgamma(n + 1) + sum(
                    c * math.log(p) - math.lgamma(c + 1) for c, p in zip(cells, probs) if c > 0
                )
                w = math.exp(log_w)
                for name, interval in (("newcombe", newcombe), ("wald", wald)):
                    lo, hi = interval(*cells, z)
                    if lo - 1e-12 <= truth <= hi + 1e-12:
                        covered[name] += w
                if f + g == 0:
                    none_discordant += w
    return [covered["newcombe"], covered["wald"], none_discordant]


def main():
    request = json.load(sys.stdin)
    intervals = [list(newcombe(e, f, g, h, z)) for e, f, g, h, z in request["tables"]]
    cases = [coverage(*case) for case in request["cases"]]
    json.dump({"intervals": intervals, "coverage": cases}, sys.stdout)


if __name__ == "__main__":
    main()
