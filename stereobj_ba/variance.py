"""Variance components: each measurement family's noise estimated from its own residuals.

Nobody knows a capture's true noise; the recipe's sigmas are guesses. For
family f with recipe sigmas, chi2_f = sum of squared residuals / sigma^2 and
redundancy r_f = (number of scalar measurements) - (the part of the unknowns
that family determines). The a-posteriori scale is s_f = sqrt(chi2_f / r_f):
the family's real sigma is s_f times the recipe's. The graph is weighted with
max(s_f, MIN_SIGMA_SCALE) (``used_scale``): residuals a thousand times below the
recipe's sigma (noiseless, simulated data) would otherwise make the information
so large that the marginals are lost to rounding.

Two redundancy estimates:
- :func:`counted_redundancy` (fast, used inside ``solve``): static corners own
  the static camera poses, clicks own the object poses, rig corners own the
  rig poses and the marker poses (the rig sees the markers thousands of times
  from close by; the static cameras a few dozen times from afar).
- the exact leverages (trace of each factor's hat matrix), computed by
  ``covariance`` from the marginals, which reports both.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .recipe import is_robust
from .residuals import FAMILIES

MIN_SIGMA_SCALE = 1e-3
GROSS_SIGMAS = 8.0        # robust_chi2: a whitened residual norm over this many sigmas is left out of the scale
MIN_REDUNDANCY = 4.0      # below it an estimated sigma's own spread is taken as at r = 4 (see estimate_inflation)


@dataclass(frozen=True)
class FamilyNoise:
    """One family's noise estimate. sigma_scale multiplies the recipe's sigmas."""

    family: str
    measurements: int       # scalar rows (2 per corner or click)
    chi2: float             # with the recipe's sigmas
    redundancy: float
    recipe_sigma_px: float  # median recipe sigma of that family (the static one is per averaged corner)

    @property
    def sigma_scale(self) -> float:
        if self.redundancy <= 0 or self.measurements == 0:
            return 1.0
        return float(np.sqrt(self.chi2 / self.redundancy))

    @property
    def used_scale(self) -> float:
        """The scale the graph is weighted with (module docstring)."""
        return max(self.sigma_scale, MIN_SIGMA_SCALE)

    @property
    def estimate_inflation(self) -> float:
        """Factor on the estimated sigma for the covariance: sqrt(r / (r - 2)), the Student-t covariance of
        a pose whose noise scale was estimated from r redundant measurements (with a flat prior on log
        sigma); r taken as at least MIN_REDUNDANCY (at most sqrt(2)). 1 where nothing was estimated."""
        if self.redundancy <= 0 or self.measurements == 0:
            return 1.0
        r = max(self.redundancy, MIN_REDUNDANCY)
        return float(np.sqrt(r / (r - 2.0)))

    @property
    def estimated_sigma_px(self) -> float:
        return self.recipe_sigma_px * self.sigma_scale

    def as_dict(self) -> dict:
        return {"measurements": self.measurements, "chi2": self.chi2, "redundancy": self.redundancy,
                "recipe_sigma_px": self.recipe_sigma_px, "estimated_sigma_px": self.estimated_sigma_px,
                "sigma_scale": self.sigma_scale}


def counted_redundancy(counts: dict, n_static: int, n_frames: int, n_markers: int, n_objects: int,
                       n_continuous: int = 0, n_phases: int = 0) -> dict:
    """family -> redundancy from parameter ownership (see module docstring). A continuous-symmetry object
    (``n_continuous`` of the ``n_objects``) owns 5 pose parameters (not its rotation about the axis) and
    one phase per annotated frame (``n_phases`` in all)."""
    own = {"static_corners": 6 * n_static, "rig_corners": 6 * (n_frames + n_markers),
           "clicks": 6 * n_objects - n_continuous + n_phases}
    return {f: max(counts[f] - own[f], 0) for f in FAMILIES}


def family_noise(chi2: dict, redundancy: dict, recipe_sigma: dict) -> dict[str, FamilyNoise]:
    return {f: FamilyNoise(f, chi2[f][1], chi2[f][0], float(redundancy[f]), float(recipe_sigma[f])) for f in FAMILIES}


def recipe_sigmas(meas) -> dict:
    med = lambda a: float(np.median(a)) if len(a) else float("nan")
    return {"static_corners": med(meas.static.sigma_px), "rig_corners": med(meas.rig.sigma_px),
            "clicks": med(meas.clicks.sigma_px)}


def rayleigh_mean(fn) -> float:
    """E[fn(rho)] for rho the norm of a 2-D unit Gaussian (Rayleigh), by the midpoint rule on [0, 12]."""
    rho = (np.arange(6000) + 0.5) * (12.0 / 6000)
    pdf = rho * np.exp(-rho ** 2 / 2)
    return float(np.sum(fn(rho) * pdf) / np.sum(pdf))


def robust_chi2(norms: np.ndarray, redundancy: float, kernel) -> float:
    """The chi2 a family's sigma scale is read from (s = sqrt(chi2 / r)) when its robust kernel, not an
    outlier test, is what keeps gross measurements out: s solves Huber's proposal 2 for 2-D residuals,
    sum_i psi(n_i / s)^2 = r E[psi(rho)^2] / 2 with psi(u) = w(u) u, bounded for every kernel (rho Rayleigh,
    unit Gaussian noise; n_i the whitened residual norms with the recipe's sigmas; w = 1 gives the plain
    chi2 / r). The plain chi2 of a family with 5 % gross clicks read a 6.6x sigma, which stretched Huber's
    corner as far and disarmed it. Started from the median (robust to any kernel), by fixed-point
    iteration.

    A residual over GROSS_SIGMAS is no draw of the noise (a Rayleigh one is, once in 1e14): it leaves the
    sum and the count alike (Cauchy's psi all but vanishes there, so misread tag ids, their corners in the
    count and not the sum, had read the rig sigma low; Huber's psi stays at k, reading it high).

    The rig corners' robust scale reads 0.5-1.4 % above their plain chi2's on clean simulated scenes (a
    fit shrinks residuals of unequal leverage unequally, which the bounded psi does not average out; at
    Cauchy's 2-D 95 % point k = 2.3849 the fit's residuals had a kurtosis of 2.09 against the noise's 2,
    and the scale read 3-6 % high): on the safe side, and left so."""
    from .graph.build import kernel_weights
    n = np.asarray(norms, float)
    n = n[np.isfinite(n)]
    if kernel.name == "none" or len(n) == 0 or redundancy <= 0:
        return float(np.sum(n ** 2))

    def w(u):
        return kernel_weights(kernel, u)
    b = rayleigh_mean(lambda rho: (w(rho) * rho) ** 2)          # E[psi(rho)^2]: 2 without a kernel
    s = max(float(np.median(n)) / np.sqrt(2 * np.log(2)), 1e-12)   # the Rayleigh median is sqrt(2 ln 2)
    for _ in range(100):
        fine = n / s <= GROSS_SIGMAS
        if not fine.any():
            break
        u = n[fine] / s
        s_new = s * np.sqrt(float(np.sum((w(u) * u) ** 2)) / (redundancy * b / 2 * np.mean(fine)))
        if abs(s_new / s - 1) < 1e-10:
            s = s_new
            break
        s = s_new
    return float(s * s * redundancy)


def kernel_read(recipe) -> list[str]:
    """The families whose robust kernel, not an outlier test, keeps gross measurements out (a kernel on the
    static or rig corners; on the clicks with outliers.enabled false): their sigma is read robustly."""
    return [f for f in FAMILIES if is_robust(recipe.robust[f])
            and not (f == "clicks" and recipe.outliers.enabled)]


def robust_family_chi2(meas, res: dict, rows: dict, redundancy: dict, recipe, chi2: dict) -> dict:
    """``chi2`` (family -> (chi2, n), as residuals.whitened_chi2 gives it) with each family of
    :func:`kernel_read` given its :func:`robust_chi2` instead (res, rows: residuals.residuals and
    residual_rows of the same fit). The solve and covariance read the same way."""
    from .residuals import row_sigmas
    sig = row_sigmas(meas)
    out = dict(chi2)
    for f in kernel_read(recipe):
        norms = np.linalg.norm(res[f] / sig[f][rows[f], None], axis=1)
        out[f] = (robust_chi2(norms, redundancy[f], recipe.robust[f]), chi2[f][1])
    return out
