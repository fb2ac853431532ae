"""The Bode figure of an identification: |Ĝ| and phase with the fitted model, and coherence.

Drawn from the JSON result (``Identification.to_dict()``, the API's ``result``) with
matplotlib's Agg backend (no pyplot state), one column per output.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter, ScalarFormatter

__all__ = ["bode_figure", "bode_png", "write_bode"]

_DPI = 110


def bode_figure(result: dict[str, Any]) -> Figure:
    frf, fitted = result["frf"], result["fitted"]
    f = np.asarray(frf["frequencies_hz"])
    outputs = frf["outputs"]
    fig = Figure(figsize=(3.2 * len(outputs), 7.0), layout="constrained")
    axes = fig.subplots(3, len(outputs), sharex=True, squeeze=False,
                        gridspec_kw={"height_ratios": [3, 2, 1.2]})  # fmt: skip
    modes = result["fit"]["modes"]
    for j, name in enumerate(outputs):
        mag, ph = np.asarray(frf["magnitude"][j]), np.asarray(frf["phase_deg"][j])
        std = np.asarray(frf["std"][j])
        ax = axes[0, j]
        ax.fill_between(f, np.maximum(mag - 1.96 * std, mag * 1e-3), mag + 1.96 * std,
                        color="C0", alpha=0.25, lw=0, label="Ĝ ± 95 %")  # fmt: skip
        ax.loglog(f, mag, ".", ms=2, color="C0", label="Ĝ (H1)")
        ax.loglog(fitted["dense_frequencies_hz"], fitted["dense_magnitude"][j], "-", lw=1,
                  color="C3", label="modal fit")  # fmt: skip
        for m in modes:
            ax.axvline(m["frequency_hz"], color="0.6", lw=0.6, ls=":")
        ax.set_title(f"torque → {name} [{frf['units'].get(name, '')}]", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        axes[1, j].semilogx(f, ph, ".", ms=2, color="C0")
        axes[1, j].semilogx(f, fitted["phase_deg"][j], "-", lw=1, color="C3")
        axes[1, j].set_ylim(-185, 185)
        axes[2, j].semilogx(f, frf["coherence"][j], "-", lw=1, color="C2")
        axes[2, j].set_ylim(0, 1.05)
        axes[2, j].set_xlabel("frequency [Hz]")
        for ax in axes[:, j]:
            ax.grid(True, which="both", alpha=0.3)
            ticks = [t for t in (1, 2, 5, 10, 20, 50, 100, 200) if f[0] <= t <= f[-1]]
            ax.set_xticks(ticks)
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
    axes[0, 0].set_ylabel("|G|")
    axes[1, 0].set_ylabel("phase [deg]")
    axes[2, 0].set_ylabel("coherence γ²")
    text = "   ".join(
        f"f{i + 1} = {m['frequency_hz']:.4f} ± {m['frequency_pm95_hz']:.4f} Hz, "
        f"ζ = {m['zeta']:.4f} ± {m['zeta_pm95']:.4f}"
        for i, m in enumerate(modes)
    )
    fig.suptitle(f"identification (95 % intervals): {text}", fontsize=9)
    return fig


def bode_png(result: dict[str, Any]) -> bytes:
    fig = bode_figure(result)
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return buf.getvalue()


def write_bode(result: dict[str, Any], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bode_png(result))
    return path
