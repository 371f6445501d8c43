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
    "vae_offset": "sigma-VAE + offset coordinate (ablation)",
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
            style = "s" if len(curve["n"]) == 1 else "o-"
            cis = curve.get("ci95")
            if cis and all(c is not None and None not in c for c in cis)\
                    and None not in curve["cost"]:
                err = np.abs(np.array(cis, float).T - np.array(curve["cost"], float)[None])
                ax.errorbar(curve["n"], curve["cost"], yerr=err, fmt=style, capsize=3,
                            ms=5, label=label)
            else:
                ax.plot(curve["n"], curve["cost"], style, label=label)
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
        ax.set_ylabel("mean best-of-N planner cost (95 % interval)")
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


def what_this_is(profile: dict[str, Any], data: dict[str, Any]) -> str:
    """The report's first line: which profile on which data, and what its numbers mean."""
    name, source = profile.get("name"), data.get("source")
    on = ("synthetic scenes" if source in (None, "synthetic")
          else f"{data.get('files')} files of `{source}`")
    if name == "quick":
        return (f"quick profile: {on}, tiny models, minutes of training: a smoke test of the "
                "pipeline, not the paper's numbers; run `--profile paper` with `--data` for "
                "those.")
    if name == "paper":
        tail = ("the paper's setup on NGSIM (not the paper's HES-4D data; its published "
                "table is below for comparison)." if source not in (None, "synthetic")
                else "the paper's setup, but not its data; add `--data` for NGSIM.")
        return f"paper profile: {on}, {tail}"
    return f"{name} profile: {on}."


def markdown(results: dict[str, Any]) -> str:
    """report.md text from `results` (with `results["figures"]` naming the PNGs)."""
    data = results.get("data", {})
    cfg = results.get("config", {})
    profile = cfg.get("profile", {})
    lines = ["# FlowPlan reproduction report", "", f"**{what_this_is(profile, data)}**", ""]
    lines += [
        f"- data: `{data.get('source')}` (hash `{data.get('hash')}`), {data.get('files')} files; "
        f"snippets train/val/test = {data.get('snippets')}; evaluated split: "
        f"{data.get('split')}, {results.get('num_eval_scenes')} scenes",
        f"- profile: `{profile.get('name')}`, seed {profile.get('seed')}, "
        f"{results.get('num_seeds', 1)} planning seed(s) per scene; evaluated scenes: "
        f"{results.get('scene_selection', 'first scenes')}",
        "- protocol (the paper's): every sampler plans WITHOUT the safety fallbacks and with "
        f"the same N = {profile.get('table_samples')} samples (the Frenet grid sized to N); "
        "[lo, hi] = 95 % paired-bootstrap interval over scenes (seed-averaged per scene); a "
        "claim that one sampler is below another is made only where the intervals do not "
        "overlap",
    ]
    if "versions" in results:
        lines.append("- versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()))
    if "timing_s" in results:
        lines.append("- wall time (s): " + ", ".join(
            f"{k} {v}" for k, v in results["timing_s"].items()))
    lines += ["", "## Motion planning metrics (ours: no fallbacks, same N)", ""]
    lines += _metrics_table(results.get("table", {}), intervals=True)
    table = results.get("table", {})
    if "FlowPlan" in table:
        lines += [""] + _table_claims(table)
    twf = results.get("table_with_fallbacks")
    if twf:
        lines += ["", "## With the two safety fallbacks (the planner as deployed: the default "
                  "grid, one seed)", ""]
        lines += _metrics_table(twf, intervals=False, fallbacks=True)
    head = _HEAD
    lines += ["", "## The paper's published table (HES-4D, different data: for comparison only)",
              "", head.rsplit("| Avg. planner cost", 1)[0] + "|", "|" + "---|" * 8]
    for name, vals in PAPER_TABLE.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    bon = results.get("best_of_n", {})
    if bon:
        lines += ["", "## Best-of-N planner cost (samples only, no fallbacks)", ""]
        lines += _best_of_n_table(bon)
        lines += ["", "Grid: the grid sized to each N (its actual size is given where it is "
                  "smaller than N)." if "frenet_grid" in bon else ""]
        lines += [""] + [f"- {t}" for t in comparison_sentences(bon)]
        lines += [f"- {t}" for t in sample_efficiency_sentences(
            results.get("sample_efficiency", {}))]
    for group_key, title in (("by_location", "location"),
                             ("by_lane_change", "whether the expert changed lanes (a label)")):
        groups = results.get(group_key)
        if groups:
            lines += ["", f"## Results by {title}", ""]
            for group, g in groups.items():
                lines += [f"### {group} ({g['num_scenes']} scenes)", ""]
                lines += _metrics_table(g.get("table", {}), intervals=True, compact=True)
                if g.get("best_of_n"):
                    lines += ["", *_best_of_n_table(g["best_of_n"]), ""]
                    lines += [f"- {t}" for t in comparison_sentences(g["best_of_n"])]
                lines.append("")
    prov = results.get("provenance")
    if prov:
        lines += ["", "## Provenance of the models", "",
                  "| stage | trained / reused | config hash | upstream hash | model hash |",
                  "|---|---|---|---|---|"]
        for stage, p in prov.items():
            why = f" ({p['reason']})" if p.get("reason") else ""
            lines.append(f"| {stage} | {p.get('action')}{why} | `{p.get('config_hash')}` | "
                         f"`{p.get('upstream_hash')}` | `{p.get('model_hash')}` |")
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
                  "| sampler | log Z (self-IS) | reverse KL (self) | ESS / n (self) | "
                  "log Z (prior, reference) | reverse KL (reference) | mass Z_q / Z_ref | "
                  "ESS / n (reference) | n | temperature |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for s, p in part.items():
            temp = f"{p['temperature']} ({p.get('temperature_mode', 'fixed')})"
            lines.append(f"| {SAMPLER_LABELS.get(s, s)} | {_fmt(p['log_z'])} | "
                         f"{_fmt(p['reverse_kl'])} | {_fmt(p['ess'], 3)} | "
                         f"{_fmt(p.get('log_z_ref'))} | {_fmt(p.get('reverse_kl_ref'))} | "
                         f"{_fmt(p.get('mass'), 3)} | {_fmt(p.get('ess_ref'), 3)} | "
                         f"{p['num_samples']} | {temp} |")
        lines.append("")
        lines.append("The target is the one the flows are trained on (exp(-E), E the cost "
                     "normalised per scene as in training, see `temperature`). The self "
                     "columns use the sampler as its own proposal (they cannot see mass it "
                     "misses); the reference columns take log Z from the N(0, I) prior of "
                     "the sampler's variable, which does not depend on the sampler. "
                     "FlowPlan, sigma-VAE and IL share the sigma-VAE latent, so their log Z "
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


_HEAD = ("| Model | Avg. jerk (m/s^3) | Avg. lat. accel (m/s^2) | Avg. progress (m) | "
         "Coll. 0.5 s | Coll. 1.0 s | Coll. 1.5 s | Coll. 2.0 s | Avg. planner cost | "
         "Fallback chosen |")


def _ci(x: Any, digits: int = 2) -> str:
    if not x or x[0] is None or x[1] is None:
        return ""
    return f" [{x[0]:.{digits}f}, {x[1]:.{digits}f}]"


def _metrics_table(table: dict[str, Any], *, intervals: bool, fallbacks: bool = False,
                   compact: bool = False) -> list[str]:
    """Markdown rows of a metrics table (with intervals where the rows carry them)."""
    if compact:
        lines = ["| Model | N | Avg. planner cost | Coll. 2.0 s | Avg. progress (m) |",
                 "|---|---|---|---|---|"]
        for name, row in table.items():
            ci = row.get("ci95", {}) if intervals else {}
            lines.append(
                f"| {name} | {row.get('num_samples', '')} | {_fmt(row.get('cost'))}"
                f"{_ci(ci.get('cost'))} | {_fmt(row.get('collision', {}).get('2.0'))}"
                f"{_ci(ci.get('collision', {}).get('2.0'))} | {_fmt(row.get('progress'))}"
                f"{_ci(ci.get('progress'))} |")
        return lines
    infeasible = any("infeasible" in row for row in table.values())
    head = "| Model | N " + _HEAD[len("| Model "):]
    if not fallbacks:
        head = head.rsplit(" Fallback chosen |", 1)[0]
    head += " Infeasible Frenet candidates / plan |" if infeasible else ""
    cols = head.count("|") - 1
    lines = [head, "|" + "---|" * cols]
    for name, row in table.items():
        ci = row.get("ci95", {}) if intervals else {}
        col, cci = row.get("collision", {}), ci.get("collision", {})
        cells = [name, str(row.get("num_samples", ""))]
        cells += [_fmt(row.get(k)) + _ci(ci.get(k)) for k in ("jerk", "lat_accel", "progress")]
        cells += [_fmt(col.get(t)) + _ci(cci.get(t)) for t in ("0.5", "1.0", "1.5", "2.0")]
        cells.append(_fmt(row.get("cost")) + _ci(ci.get("cost")))
        if fallbacks:
            cells.append(_fmt(row.get("fallback_rate")))
        if infeasible:
            frenet = str(row.get("sampler", "")).startswith("frenet")
            cells.append(_fmt(row.get("infeasible"), 1) if frenet and "infeasible" in row
                         else "")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _best_of_n_table(bon: dict[str, Any]) -> list[str]:
    ns = sorted({n for c in bon.values() for n in c.get("requested_n", c["n"])})
    lines = ["| sampler | " + " | ".join(f"N={n}" for n in ns) + " |",
             "|" + "---|" * (len(ns) + 1)]
    for sampler, c in bon.items():
        req = c.get("requested_n", c["n"])
        cis = c.get("ci95") or [None] * len(req)
        cells = {}
        for i, n in enumerate(req):
            used = f" (N={c['n'][i]})" if c["n"][i] != n else ""
            cells[n] = f"{_fmt(c['cost'][i])}{_ci(cis[i])}{used}"
        lines.append(f"| {SAMPLER_LABELS.get(sampler, sampler)} | "
                     + " | ".join(cells.get(n, "") for n in ns) + " |")
    return lines


def comparison_sentences(bon: dict[str, Any]) -> list[str]:
    """FlowPlan against every other sampler, at each N both have: "below" / "above" only
    where the 95 % intervals do not overlap, "not separated" otherwise."""
    from flowplan_jax.stats import intervals_separate

    if "flowplan" not in bon:
        return []
    fp = bon["flowplan"]
    fp_req = fp.get("requested_n", fp["n"])
    out = []
    for other, c in bon.items():
        if other == "flowplan" or not c.get("ci95") or not fp.get("ci95"):
            continue
        req = c.get("requested_n", c["n"])
        below, above, tied = [], [], []
        for i, n in enumerate(fp_req):
            if n not in req:
                continue
            a, b = fp["ci95"][i], c["ci95"][req.index(n)]
            if not intervals_separate(a, b):
                tied.append(n)
            elif a[1] < b[0]:
                below.append(n)
            else:
                above.append(n)
        label = SAMPLER_LABELS.get(other, other)
        parts = []
        if below:
            parts.append(f"FlowPlan below {label} at N = {below}")
        if above:
            parts.append(f"FlowPlan above {label} at N = {above}")
        if tied:
            parts.append(f"FlowPlan vs {label}: not separated at N = {tied}")
        if parts:
            out.append("; ".join(parts) + ".")
    return out


def _criterion_phrase(ns: list[int], holds: list[bool], smallest: int | None,
                      yes: str, no: str) -> str:
    """`yes` "from N = n" only where it holds at n and at every larger N."""
    if smallest is not None:
        return f"{yes} from N = {smallest}"
    top = max(ns) if ns else None
    where = [n for n, h in zip(ns, holds, strict=True) if h]
    if where:
        return f"{yes} at N = {where} only, not at every larger N up to {top}"
    return f"{no} at any N up to {top}"


def sample_efficiency_sentences(se: dict[str, Any]) -> list[str]:
    """One sentence per reference of `results["sample_efficiency"]`: the smallest N from
    which FlowPlan's 95 % interval lies below the reference's (unpaired intervals), and the
    same for the paired difference's interval (below 0). Only what the booleans say."""
    out = []
    for entry in se.values():
        ref = entry["reference"]
        label = SAMPLER_LABELS.get(ref["sampler"], ref["sampler"])
        ref_n = f"best-of-{ref['n']}"
        if ref.get("fallback"):
            ref_n += f" (its largest N; {ref['n_target']} was not evaluated)"
        ns = entry["flowplan_n"]
        a = _criterion_phrase(ns, entry["interval_below"], entry["smallest_n_interval_below"],
                              "FlowPlan's interval lies below it",
                              "FlowPlan's interval is not below it")
        b = _criterion_phrase(ns, entry["paired_below"], entry["smallest_n_paired_below"],
                              "paired difference below 0", "paired difference not below 0")
        out.append(f"Sample efficiency vs {label} {ref_n} (cost {_fmt(ref['cost'])}"
                   f"{_ci(ref.get('ci95'))}): {a} ({b}).")
    return out


def _table_claims(table: dict[str, Any]) -> list[str]:
    """The table's planner cost: FlowPlan against every other row, by interval overlap."""
    from flowplan_jax.stats import intervals_separate

    fp = table["FlowPlan"].get("ci95", {}).get("cost")
    out = []
    for name, row in table.items():
        other = row.get("ci95", {}).get("cost")
        if name == "FlowPlan" or fp is None or other is None:
            continue
        if not intervals_separate(fp, other):
            out.append(f"- planner cost, FlowPlan vs {name}: not separated.")
        elif fp[1] < other[0]:
            out.append(f"- planner cost: FlowPlan below {name}.")
        else:
            out.append(f"- planner cost: FlowPlan above {name}.")
    return out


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
    per_scene = results.pop("per_scene", None)
    if per_scene is not None:  # compact, next to results.json (it is large)
        (out / "per_scene.json").write_text(json.dumps(_finite(per_scene)) + "\n")
        results["per_scene_file"] = "per_scene.json"
    clean = _finite(results)
    (out / "results.json").write_text(json.dumps(clean, indent=1) + "\n")
    (out / "report.md").write_text(markdown(clean))
    return clean
