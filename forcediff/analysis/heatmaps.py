"""Force–motion heatmaps (paper Fig. 7).

For every judged timestep of every evaluation episode: the measured net force (and,
separately, the measured peak taxel force) against the TCP displacement over the next 0.8 s
(:func:`forcediff.analysis.reactions.displacement_next`). One 2-D histogram per policy and
force, all on the same bins, with the thresholds F_net / F_peak as dashed vertical lines and
the 0.5 cm failed-reaction displacement as a dotted horizontal one: counts in the lower right
(large force, little motion) are failures to react.
"""

from __future__ import annotations

import numpy as np

from forcediff.analysis.figures import save_figure
from forcediff.analysis.reactions import MIN_REACTION_DISPLACEMENT, REACTION_STEPS, displacement_next
from forcediff.safety import F_NET, F_PEAK

FORCES: dict[str, tuple[str, float]] = {
    "f_net": ("measured net force (N)", F_NET),
    "f_peak": ("measured peak tactile force (N)", F_PEAK),
}
"""Force trace key -> (axis label, threshold)."""


def _get(ep, key):
    return ep[key] if isinstance(ep, dict) else getattr(ep, key)


def force_motion_samples(episodes, steps: int = REACTION_STEPS) -> dict[str, np.ndarray]:
    """Per-timestep samples of all episodes: ``f_net``, ``f_peak`` (N) and ``disp`` (m),
    each (N,), the last ``steps`` steps of every episode dropped (no full future)."""
    out = {"f_net": [], "f_peak": [], "disp": []}
    for ep in episodes:
        d = displacement_next(_get(ep, "tcp_pos"), steps)
        keep = np.isfinite(d)
        out["disp"].append(d[keep])
        for k in ("f_net", "f_peak"):
            f = np.asarray(_get(ep, k), dtype=np.float64).reshape(-1)
            if len(f) != len(d):
                raise ValueError(f"trace '{k}' has {len(f)} steps but tcp_pos has {len(d)}")
            out[k].append(f[keep])
    return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in out.items()}


def common_edges(samples_by_policy: dict[str, dict], n_force_bins: int = 30, n_disp_bins: int = 25,
                 force_max: dict | None = None, disp_max: float | None = None) -> dict[str, np.ndarray]:
    """Bin edges shared by every policy: ``f_net`` and ``f_peak`` from 0 N to the largest
    value seen (at least 1.5 x the threshold), ``disp`` from 0 m to the largest displacement
    seen (at least 2 x 0.5 cm). Explicit maxima override."""
    edges = {}
    for k, (_, thr) in FORCES.items():
        hi = (force_max or {}).get(k)
        if hi is None:
            seen = [float(np.max(s[k])) for s in samples_by_policy.values() if len(s[k])]
            hi = max([1.5 * thr, *seen])
        edges[k] = np.linspace(0.0, hi, n_force_bins + 1)
    if disp_max is None:
        seen = [float(np.max(s["disp"])) for s in samples_by_policy.values() if len(s["disp"])]
        disp_max = max([2 * MIN_REACTION_DISPLACEMENT, *seen])
    edges["disp"] = np.linspace(0.0, disp_max, n_disp_bins + 1)
    return edges


def histogram(force, disp, force_edges, disp_edges) -> np.ndarray:
    """(n_force_bins, n_disp_bins) counts; bins are [lo, hi) except the last, [lo, hi].
    Values beyond the outer edges are clipped into the outer bins, so no sample is lost."""
    f = np.clip(np.asarray(force, dtype=np.float64), force_edges[0], force_edges[-1])
    d = np.clip(np.asarray(disp, dtype=np.float64), disp_edges[0], disp_edges[-1])
    h, _, _ = np.histogram2d(f, d, bins=[force_edges, disp_edges])
    return h.astype(np.int64)


def failed_reaction_counts(samples: dict[str, np.ndarray]) -> dict[str, int]:
    """Samples above each force threshold with displacement < 0.5 cm (per force)."""
    still = samples["disp"] < MIN_REACTION_DISPLACEMENT
    return {k: int(np.sum(still & (samples[k] > thr))) for k, (_, thr) in FORCES.items()}


def plot_force_motion(samples_by_policy: dict[str, dict], out_stem=None, edges: dict | None = None):
    """Draw the heatmap grid: one row per policy, columns net force | peak tactile force.

    Colour is log-count, one scale for all panels; displacement is shown in cm. Saves
    ``<out_stem>.png`` and ``.pdf`` when given. Returns the figure.
    """
    from forcediff.analysis.figures import pyplot

    plt = pyplot()
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter

    from forcediff.analysis.tables import ordered_policies

    names = ordered_policies(samples_by_policy)
    if not names:
        raise ValueError("no policies to plot")
    edges = edges or common_edges(samples_by_policy)
    hists = {(p, k): histogram(samples_by_policy[p][k], samples_by_policy[p]["disp"], edges[k], edges["disp"])
             for p in names for k in FORCES}
    vmax = max(1, max(int(h.max()) for h in hists.values()))
    norm = LogNorm(vmin=1, vmax=vmax)
    fig, axes = plt.subplots(len(names), 2, figsize=(9, 2.6 * len(names) + 0.6), squeeze=False)
    mesh = None
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, p in enumerate(names):
        frc = failed_reaction_counts(samples_by_policy[p])
        for j, (k, (label, thr)) in enumerate(FORCES.items()):
            ax = axes[i, j]
            h = hists[(p, k)].astype(float)
            h[h == 0] = np.nan
            mesh = ax.pcolormesh(edges[k], 100 * edges["disp"], h.T, norm=norm, cmap="viridis")
            ax.axvline(thr, color="k", ls="--", lw=1.2)
            ax.axhline(100 * MIN_REACTION_DISPLACEMENT, color="0.4", ls=":", lw=1)
            ax.set_xlim(edges[k][0], edges[k][-1])
            ax.set_ylim(100 * edges["disp"][0], 100 * edges["disp"][-1])
            ax.set_title(f"{letters[(2 * i + j) % 26]}) {p}: {k.replace('f_', '')} force "
                         f"(n = {len(samples_by_policy[p][k])}, failed = {frc[k]})", fontsize=9)
            ax.set_xlabel(label, fontsize=8)
            if j == 0:
                ax.set_ylabel("displacement next 0.8 s (cm)", fontsize=8)
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    cax = fig.add_axes((0.89, 0.12, 0.02, 0.76))
    cb = fig.colorbar(mesh, cax=cax)
    cb.set_label("timesteps per cell (log)", fontsize=8)
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    cb.ax.yaxis.set_major_formatter(plain)
    if vmax < 10:  # less than a decade: label the minor ticks too
        cb.ax.yaxis.set_minor_formatter(plain)
    cb.ax.tick_params(labelsize=7, which="both")
    save_figure(fig, out_stem)
    return fig
