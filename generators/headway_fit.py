"""Fit the time-headway distribution that calibrates the driver population (the paper's Fig. 7).

Log-normal, gamma and normal fits (scipy, maximum likelihood) to observed time headways, compared by the KL divergence
of the fitted distribution's bin probabilities from the empirical histogram and by the sum of squared errors between
the histogram density and the fitted density at the bin centres. The bundled prior
(``generators/data/headway_prior.json``) was made from the NGSIM I-80 tidy car-following set with::

    tae-stress data fit-headway PATH/ngsim_i80_emd_cf_pairs_tidy/df.csv.gz --out generators/data/headway_prior.json
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
from scipy import stats

from generators.errors import BadInput

HISTOGRAM_BINS = 40


def _bin_probabilities(dist, edges: np.ndarray) -> np.ndarray:
    cdf = dist.cdf(edges)
    return np.diff(cdf)


def fit_headways(headways_s: np.ndarray, bins: int = HISTOGRAM_BINS) -> dict:
    """Fit log-normal, gamma and normal distributions to time headways (s) and score each against the histogram.

    Args:
        headways_s: [N] positive time headways (s); non-finite and non-positive values are dropped.
        bins: number of histogram bins between the 0.5% and 99.5% quantiles.

    Returns:
        ``{"n", "median_s", "lognormal": {"mu", "sigma", "kl", "sse"}, "gamma": {"shape", "scale", ...},
        "normal": {"mean", "std", ...}, "best"}`` where mu and sigma are the mean and standard deviation of ln(headway).
    """
    h = np.asarray(headways_s, dtype=np.float64)
    h = h[np.isfinite(h) & (h > 0)]
    if h.size < 10:
        raise BadInput(f"need at least 10 positive finite headways to fit, got {h.size}")
    lo, hi = np.quantile(h, [0.005, 0.995])
    edges = np.linspace(lo, hi, bins + 1)
    counts, _ = np.histogram(h, bins=edges)
    p_emp = counts / counts.sum()
    dens_emp = p_emp / np.diff(edges)
    centres = 0.5 * (edges[1:] + edges[:-1])

    s, _, scale = stats.lognorm.fit(h, floc=0.0)
    a, _, g_scale = stats.gamma.fit(h, floc=0.0)
    mean, std = stats.norm.fit(h)
    fits = {
        "lognormal": (stats.lognorm(s, 0.0, scale), {"mu": float(np.log(scale)), "sigma": float(s)}),
        "gamma": (stats.gamma(a, 0.0, g_scale), {"shape": float(a), "scale": float(g_scale)}),
        "normal": (stats.norm(mean, std), {"mean": float(mean), "std": float(std)}),
    }
    out: dict = {"n": int(h.size), "median_s": float(np.median(h)), "bins": bins}
    for name, (dist, params) in fits.items():
        q = _bin_probabilities(dist, edges)
        q = q / q.sum()
        mask = p_emp > 0
        kl = float(np.sum(p_emp[mask] * np.log(p_emp[mask] / np.maximum(q[mask], 1e-12))))
        sse = float(np.sum((dens_emp - dist.pdf(centres)) ** 2))
        out[name] = {**params, "kl": kl, "sse": sse}
    out["best"] = min(("lognormal", "gamma", "normal"), key=lambda k: out[k]["kl"])
    return out


def read_headway_column(path: str | Path) -> np.ndarray:
    """Time headways (s) from a table with a ``time_headway`` column (.csv, .csv.gz or .parquet)."""
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise BadInput(f"{path} does not exist")
    if path.suffix == ".parquet":
        frame = pd.read_parquet(path, columns=["time_headway"])
    else:
        frame = pd.read_csv(path)
    if "time_headway" not in frame.columns:
        raise BadInput(f"{path} has no 'time_headway' column (columns: {list(frame.columns)[:12]}...)")
    h = pd.to_numeric(frame["time_headway"], errors="coerce").to_numpy(np.float64)
    return h[(h > 0) & (h < 9999)]


def load_headway_prior(path: str | Path | None = None) -> dict:
    """The headway fit the population is calibrated on: the bundled NGSIM I-80 fit, or the JSON at ``path``."""
    if path is None:
        text = resources.files("generators").joinpath("data/headway_prior.json").read_text()
    else:
        text = Path(path).read_text()
    prior = json.loads(text)
    for key in ("mu", "sigma"):
        if key not in prior.get("lognormal", {}):
            raise BadInput(f"headway prior {path or 'bundled'} lacks lognormal.{key}; remake it with fit-headway")
    return prior


def plot_fits(headways_s: np.ndarray, fit: dict, path: str | Path) -> Path:
    """Histogram of time headways (s) with the three fitted densities, as the paper's Fig. 7; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.asarray(headways_s, dtype=np.float64)
    h = h[np.isfinite(h) & (h > 0)]
    lo, hi = np.quantile(h, [0.005, 0.995])
    grid = np.linspace(lo, hi, 300)
    ln, ga, no = fit["lognormal"], fit["gamma"], fit["normal"]
    curves = {
        "log-normal": stats.lognorm(ln["sigma"], 0.0, np.exp(ln["mu"])).pdf(grid),
        "gamma": stats.gamma(ga["shape"], 0.0, ga["scale"]).pdf(grid),
        "normal": stats.norm(no["mean"], no["std"]).pdf(grid),
    }
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.hist(h, bins=fit.get("bins", HISTOGRAM_BINS), range=(lo, hi), density=True, color="0.8", label="observed")
    for name, pdf in curves.items():
        key = name.replace("-", "")
        ax.plot(grid, pdf, label=f"{name} (KL {fit[key]['kl']:.4f}, SSE {fit[key]['sse']:.3f})")
    ax.set_xlabel("time headway (s)")
    ax.set_ylabel("density")
    ax.set_title(f"Time headway fits (n = {fit['n']}, median {fit['median_s']:.2f} s)")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
