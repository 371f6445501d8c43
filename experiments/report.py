"""Report writer: `results.json` -> figures and `report.md`.

Every number in report.md is read from the results dict that is written to results.json
in the same call; nothing is typed in by hand except the paper's published table, which
is labelled as such (HES-4D data, not ours).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

# Published in the paper (table "Motion Planning Metrics", HES-4D, a private dataset).
PAPER_TABLE = {
    "Human": (4.14, 1.93, 13.05, 0.00, 0.00, 0.00, 0.00),
    "Polynomial Frenet": (3.03, 3.89, 13.27, 0.00, 0.00, 0.01, 0.02),
    "NAF": (1.59, 4.10, 10.44, 0.00, 0.00, 0.03, 0.11),
    "sigma-VAE": (3.47, 3.20, 13.29, 0.00, 0.00, 0.00, 0.1),
    "FlowPlan": (1.53, 3.05, 13.21, 0.00, 0.00, 0.00, 0.1),
}
SAMPLER_LABELS = {
    "flowplan": "FlowPlan",
    "vae": "sigma-VAE",
    "naf": "NAF",
    "il": "IL",
    "frenet_random": "Polynomial Frenet (random)",
    "frenet_grid": "Polynomial Frenet (grid)",
}


def _finite(x: Any) -> Any:
    """JSON-safe copy: numpy scalars to floats, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def _finish(fig: Any, ax: Any, path: Path, *, legend: bool) -> None:
    """Grid, optional legend, tight layout, save as PNG, close."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def figures(results: dict[str, Any], folder: Path) -> dict[str, str]:
    """Draw the report's figures from `results`; returns {name: file name}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    made = {}
    bon = results.get("best_of_n", {})
    if bon:
        fig, ax = plt.subplots(figsize=(6, 4))
        for sampler, curve in bon.items():
            label = SAMPLER_LABELS.get(sampler, sampler)
            if len(curve["n"]) == 1:
                ax.plot(curve["n"], curve["cost"], "s", ms=8, label=label)
            else:
                ax.plot(curve["n"], curve["cost"], "o-", label=label)
        # A single random sample can be absurd (N = 1 Frenet); keep the axis on the bulk and
        # mark what lies above it instead of letting one point flatten every curve.
        bulk = [c for curve in bon.values() for n, c in zip(curve["n"], curve["cost"], strict=True)
                if n >= 4 and c is not None]
        if bulk:
            lo, hi = min(bulk), max(bulk)
            top = hi + 0.15 * (hi - lo + 1e-6)
            ax.set_ylim(lo - 0.05 * (hi - lo + 1e-6), top)
            off = [f"{SAMPLER_LABELS.get(s, s)} N={n}: {c:.0f}"
                   for s, curve in bon.items()
                   for n, c in zip(curve["n"], curve["cost"], strict=True)
                   if c is not None and c > top]
            if off:
                ax.text(0.98, 0.97, "off scale: " + "; ".join(off), transform=ax.transAxes,
                        ha="right", va="top", fontsize=7)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("number of samples N")
        ax.set_ylabel("mean best-of-N planner cost")
        ax.set_title("(a) best-of-N planner cost")
        _finish(fig, ax, folder / "best_of_n.png", legend=True)
        made["best_of_n"] = "best_of_n.png"
    cem = results.get("cem_density")
    if cem:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(cem["iteration"], cem["mean_cost"], "o-", color="C0")
        ax.set_xlabel("CEM iterations on FlowPlan log-density")
        ax.set_ylabel("average planner cost of the CEM set", color="C0")
        ax2 = ax.twinx()
        ax2.plot(cem["iteration"], cem["mean_log_density"], "s--", color="C1")
        ax2.set_ylabel("mean log q of the CEM set", color="C1")
        ax.set_title("(b) CEM on flow density")
        _finish(fig, ax, folder / "cem_density.png", legend=False)
        made["cem_density"] = "cem_density.png"
    cc = results.get("cem_cost")
    if cc and "flowplan" in bon:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(bon["flowplan"]["n"], bon["flowplan"]["cost"], "o-", label="FlowPlan best-of-N")
        ax.plot(cc["total_samples"], cc["cost"], "s-", label="FlowPlan + CEM on cost")
        for k, n, c in zip(cc["iterations"], cc["total_samples"], cc["cost"], strict=True):
            ax.annotate(f"{k} it", (n, c), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("total samples costed")
        ax.set_ylabel("mean best planner cost")
        ax.set_title("CEM refinement on the planner cost")
        _finish(fig, ax, folder / "cem_cost.png", legend=True)
        made["cem_cost"] = "cem_cost.png"
    sweep = results.get("latent_sweep")
    if sweep and sweep.get("latent_dim"):
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(sweep["latent_dim"], sweep["flowplan_cost"], "o-", label="FlowPlan")
        ax.plot(sweep["latent_dim"], sweep["vae_cost"], "s--", label="sigma-VAE")
        ax.set_xscale("log", base=2)
        ax.set_xticks(sweep["latent_dim"], [str(d) for d in sweep["latent_dim"]])
        ax.set_xlabel("latent size D")
        ax.set_ylabel("average plan cost")
        ax.set_title("latent size sweep")
        _finish(fig, ax, folder / "latent_sweep.png", legend=True)
        made["latent_sweep"] = "latent_sweep.png"
    return made


def vae_figures(vae: Any, scenes: Any, folder: Path, seed: int = 0) -> dict[str, str]:
    """The sigma-VAE Gaussian-sample and interpolation figures (models.vae_figures)."""
    import jax

    from flowplan_jax.models import vae_figures as vf

    folder.mkdir(parents=True, exist_ok=True)
    idx = vf.pick_scenes(scenes, 3, seed)
    vf.gaussian_samples_figure(
        vae, scenes, idx, folder / "vae_gaussian_samples.png", num_samples=128,
        key=jax.random.key(seed),
    )
    vf.interpolation_figure(vae, scenes, vf._interp_pairs(vae, scenes, 2),
                            folder / "vae_interpolation.png")
    return {"vae_gaussian_samples": "vae_gaussian_samples.png",
            "vae_interpolation": "vae_interpolation.png"}


def markdown(results: dict[str, Any]) -> str:
    """report.md text from `results` (with `results["figures"]` naming the PNGs)."""
    lines = ["# FlowPlan reproduction report", ""]
    data = results.get("data", {})
    cfg = results.get("config", {})
    profile = cfg.get("profile", {})
    lines += [
        f"- data: `{data.get('source')}` (hash `{data.get('hash')}`), {data.get('files')} files; "
        f"snippets train/val/test = {data.get('snippets')}; evaluated split: "
        f"{data.get('split')}, first {results.get('num_eval_scenes')} scenes",
        f"- profile: `{profile.get('name')}`, seed {profile.get('seed')}; table plans use "
        f"N = {profile.get('table_samples')} samples + the 2 safety fallbacks",
    ]
    if "versions" in results:
        lines.append("- versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()))
    if "timing_s" in results:
        lines.append("- wall time (s): " + ", ".join(
            f"{k} {v}" for k, v in results["timing_s"].items()))
    lines += ["", "## Motion planning metrics (ours)", ""]
    head = ("| Model | Avg. jerk (m/s^3) | Avg. lat. accel (m/s^2) | Avg. progress (m) | "
            "Coll. 0.5 s | Coll. 1.0 s | Coll. 1.5 s | Coll. 2.0 s | Avg. planner cost | "
            "Fallback chosen |")
    lines += [head, "|" + "---|" * 10]
    for name, row in results.get("table", {}).items():
        col = row.get("collision", {})
        lines.append(
            f"| {name} | {_fmt(row.get('jerk'))} | {_fmt(row.get('lat_accel'))} | "
            f"{_fmt(row.get('progress'))} | {_fmt(col.get('0.5'))} | {_fmt(col.get('1.0'))} | "
            f"{_fmt(col.get('1.5'))} | {_fmt(col.get('2.0'))} | {_fmt(row.get('cost'))} | "
            f"{_fmt(row.get('fallback_rate'))} |"
        )
    lines += ["", "## The paper's published table (HES-4D, different data: for comparison only)",
              "", head.rsplit("| Avg. planner cost", 1)[0] + "|", "|" + "---|" * 8]
    for name, vals in PAPER_TABLE.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    bon = results.get("best_of_n", {})
    if bon:
        lines += ["", "## Best-of-N planner cost (samples only, no fallbacks)", ""]
        ns = sorted({n for c in bon.values() for n in c["n"]})
        lines += ["| sampler | " + " | ".join(f"N={n}" for n in ns) + " |",
                  "|" + "---|" * (len(ns) + 1)]
        for sampler, c in bon.items():
            by_n = dict(zip(c["n"], c["cost"], strict=True))
            lines.append(f"| {SAMPLER_LABELS.get(sampler, sampler)} | "
                         + " | ".join(_fmt(by_n.get(n)) for n in ns) + " |")
        lines += ["", _where_flowplan_stands(bon)]
    cem = results.get("cem_density")
    if cem:
        lines += ["", "## CEM on the FlowPlan density (figure b)", "",
                  "| iteration | " + " | ".join(str(i) for i in cem["iteration"]) + " |",
                  "|" + "---|" * (len(cem["iteration"]) + 1),
                  "| mean cost of the CEM set | " + " | ".join(_fmt(c) for c in cem["mean_cost"])
                  + " |",
                  "| mean log q | " + " | ".join(_fmt(c) for c in cem["mean_log_density"]) + " |"]
    cc = results.get("cem_cost")
    if cc:
        lines += ["", "## CEM on the planner cost (appendix, refinement)", "",
                  "| CEM iterations | total samples | mean best cost |", "|---|---|---|"]
        for k, n, c in zip(cc["iterations"], cc["total_samples"], cc["cost"], strict=True):
            lines.append(f"| {k} | {n} | {_fmt(c)} |")
    sweep = results.get("latent_sweep")
    if sweep and sweep.get("latent_dim"):
        lines += ["", "## Latent size sweep", "",
                  "| D | FlowPlan plan cost | sigma-VAE plan cost | VAE val pos. err. 2 s (m) |",
                  "|---|---|---|---|"]
        for i, d in enumerate(sweep["latent_dim"]):
            lines.append(f"| {d} | {_fmt(sweep['flowplan_cost'][i])} | "
                         f"{_fmt(sweep['vae_cost'][i])} | "
                         f"{_fmt(sweep['vae_pos_err_2s_median'][i])} |")
    part = results.get("partition")
    if part:
        lines += ["", "## Partition function, reverse KL, effective sample size", "",
                  "| sampler | log Z (IS) | reverse KL | ESS / n | n | temperature |",
                  "|---|---|---|---|---|---|"]
        for s, p in part.items():
            lines.append(f"| {SAMPLER_LABELS.get(s, s)} | {_fmt(p['log_z'])} | "
                         f"{_fmt(p['reverse_kl'])} | {_fmt(p['ess'], 3)} | {p['num_samples']} | "
                         f"{p['temperature']} |")
        lines.append("")
        lines.append("FlowPlan, sigma-VAE and IL share the sigma-VAE latent, so their log Z "
                     "estimate one quantity; NAF's variable is the 40-d control space.")
    vae = results.get("vae")
    if vae:
        lines += ["", "## sigma-VAE (validation, last epoch)", ""]
        lines += [f"- {k}: {_fmt(v, 3) if not isinstance(v, list) else [round(x, 3) for x in v]}"
                  for k, v in vae.items()]
    figs = results.get("figures", {})
    if figs:
        lines += ["", "## Figures", ""]
        lines += [f"![{name}](figures/{file})" for name, file in figs.items()]
    return "\n".join(lines) + "\n"


def _where_flowplan_stands(bon: dict[str, Any]) -> str:
    """One sentence per N comparing FlowPlan with the random Frenet sampler (from results)."""
    if "flowplan" not in bon or "frenet_random" not in bon:
        return ""
    fp = dict(zip(bon["flowplan"]["n"], bon["flowplan"]["cost"], strict=True))
    fr = dict(zip(bon["frenet_random"]["n"], bon["frenet_random"]["cost"], strict=True))
    wins = [n for n in fp if n in fr and fp[n] < fr[n]]
    losses = [n for n in fp if n in fr and fp[n] >= fr[n]]
    return (f"FlowPlan has the lower best-of-N cost than random Frenet sampling at N = "
            f"{wins or 'none'}; Frenet is as good or better at N = {losses or 'none'}.")


def write_outputs(
    results: dict[str, Any], out: Path, *, vae: Any = None, scenes: Any = None
) -> dict[str, Any]:
    """Figures, results.json and report.md into `out` (figures in `out/figures`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = figures(results, out / "figures")
    if vae is not None and scenes is not None:
        figs |= vae_figures(vae, scenes, out / "figures")
    results["figures"] = figs
    clean = _finite(results)
    (out / "results.json").write_text(json.dumps(clean, indent=1) + "\n")
    (out / "report.md").write_text(markdown(clean))
    return clean
