"""Covariance and observability reports: one self-contained HTML file (figures embedded as
base64 PNG, no external resources, opens offline), the figures as PNG files and the tables
as CSV, all in one folder.

    write_report("out/", result=result_dict, identify=identify_dict, design=design_dict)

The inputs are the JSON documents the CLI writes: a calibration result
(``CalibrationResult.to_dict()`` plus ``provenance``), an identifiability analysis
(``Identifiability.to_dict()``) and a pose design. A section whose input is missing is
left out and listed under "Not shown", never filled with made-up content.
"""

from __future__ import annotations

import base64
import datetime
import html
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from pandas.api.types import is_numeric_dtype
from redcal.estimation.errors import InputError
from redcal.estimation.io import atomic_write, write_bytes
from redcal.estimation.mechanism import Mechanism
from redcal.reports import figures
from redcal.reports.workspace import std_map, tool_points
from scipy import stats

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0 auto;
       max-width: 1100px; padding: 1.5em 2em 4em; color: #222; line-height: 1.45; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; }
h2 { font-size: 1.3em; border-bottom: 2px solid #1f77b4; padding-bottom: 0.2em; margin-top: 2em; }
h3 { font-size: 1.05em; margin-top: 1.4em; }
table { border-collapse: collapse; margin: 0.6em 0 1em; font-size: 0.88em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #eef3f8; } td.l, th.l { text-align: left; }
tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; margin-top: 0.3em; }
.meta { color: #555; font-size: 0.9em; } .ok { color: #2a7a2a; font-weight: 600; }
.bad { color: #b22222; font-weight: 600; } .note { background: #fff8e1; padding: 0.5em 0.8em;
       border-left: 4px solid #f0b400; } code { background: #f3f3f3; padding: 0 0.2em; }
nav ul { columns: 2; font-size: 0.9em; } .files { font-size: 0.85em; color: #555; }
.scroll { overflow-x: auto; } caption { caption-side: top; text-align: left; font-size: 0.9em;
       color: #444; padding-bottom: 0.3em; }
"""


def _esc(x: object) -> str:
    return html.escape(str(x))


def _fmt(x: object, spec: str | None = None) -> str:
    if x is None:
        return ""
    if isinstance(x, bool | np.bool_):
        return "yes" if x else "no"
    if isinstance(x, int | float | np.integer | np.floating):
        v = float(x)
        if not np.isfinite(v):
            return "" if np.isnan(v) else ("∞" if v > 0 else "-∞")
        if spec:
            return format(v, spec)
        if isinstance(x, int | np.integer):
            return str(int(x))
        return f"{v:.6g}" if v == 0 or 1e-3 <= abs(v) < 1e6 else f"{v:.4e}"
    return str(x)


class Report:
    """An HTML report under construction: sections of text, tables and figures.

    Every table is also written as ``<name>.csv`` and every figure as ``<name>.png`` in
    ``out_dir``; ``write()`` writes the HTML with the figures embedded."""

    def __init__(self, out_dir: str | Path, title: str, subtitle: str = ""):
        self.out = Path(out_dir)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out}: exists and is not a folder")
        self.out.mkdir(parents=True, exist_ok=True)
        self.title, self.subtitle = title, subtitle
        self.parts: list[str] = []
        self.toc: list[tuple[str, str]] = []
        self.files: list[Path] = []
        self.omitted: list[tuple[str, str]] = []

    def section(self, title: str) -> None:
        anchor = f"s{len(self.toc) + 1}"
        self.toc.append((anchor, title))
        self.parts.append(f'<h2 id="{anchor}">{_esc(title)}</h2>')

    def heading(self, title: str) -> None:
        self.parts.append(f"<h3>{_esc(title)}</h3>")

    def text(self, text: str, cls: str | None = None) -> None:
        """A paragraph of plain text (escaped)."""
        attr = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{attr}>{_esc(text)}</p>")

    def markup(self, fragment: str) -> None:
        """A fragment of HTML built by the caller from escaped parts."""
        self.parts.append(fragment)

    def items(self, items: Sequence[str]) -> None:
        self.parts.append("<ul>" + "".join(f"<li>{_esc(i)}</li>" for i in items) + "</ul>")

    def omit(self, what: str, reason: str) -> None:
        self.omitted.append((what, reason))

    def table(
        self,
        name: str,
        frame: pd.DataFrame,
        caption: str = "",
        formats: dict[str, str] | None = None,
        left: Sequence[str] = (),
        show: Sequence[str] | None = None,
        max_rows: int = 60,
    ) -> None:
        """An HTML table of ``frame`` (columns formatted by ``formats``; only the columns
        ``show`` when given; the first ``max_rows`` rows), saved whole as ``<name>.csv``."""
        path = self.csv(name, frame)
        shown = (frame if show is None else frame[list(show)]).head(max_rows)
        formats = formats or {}
        left = set(left) | {c for c in shown.columns if not is_numeric_dtype(shown[c])}
        cls = {c: ' class="l"' if c in left else "" for c in shown.columns}
        head = "".join(f"<th{cls[c]}>{_esc(c)}</th>" for c in shown.columns)
        rows = []
        for rec in shown.itertuples(index=False):
            cells = "".join(
                f"<td{cls[c]}>{_esc(_fmt(v, formats.get(c)))}</td>"
                for c, v in zip(shown.columns, rec, strict=True)
            )
            rows.append(f"<tr>{cells}</tr>")
        cap = f"<caption>{_esc(caption)}</caption>" if caption else ""
        cut = [f"{frame.shape[1]} columns"] if show is not None else []
        cut += [f"{len(frame)} rows"] if len(frame) > max_rows else []
        more = f" (all {' and '.join(cut)})" if cut else ""
        self.parts.append(
            f'<div class="scroll"><table>{cap}<thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(rows)}</tbody></table></div>"
            f'<p class="files">table{more}: <code>{_esc(path.name)}</code></p>'
        )

    def csv(self, name: str, frame: pd.DataFrame) -> Path:
        """Write ``frame`` whole as ``<name>.csv`` (atomically) and list it."""
        path = self.out / f"{name}.csv"
        with atomic_write(path) as tmp:
            frame.to_csv(tmp, index=False)
        self.files.append(path)
        return path

    def figure(self, name: str, fig, caption: str = "") -> None:
        """Embed a matplotlib Figure (and write it as ``<name>.png``)."""
        data = figures.png(fig)
        path = self.out / f"{name}.png"
        write_bytes(data, path)
        self.files.append(path)
        src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
        self.parts.append(
            f'<figure><img alt="{_esc(caption or name)}" src="{src}">'
            f"<figcaption>{_esc(caption)} (<code>{_esc(path.name)}</code>)</figcaption></figure>"
        )

    def write(self, filename: str = "report.html") -> Path:
        if self.omitted:
            self.section("Not shown")
            self.text("These sections are left out because their input is missing:")
            self.items([f"{what}: {why}" for what, why in self.omitted])
        toc = "".join(f'<li><a href="#{a}">{_esc(t)}</a></li>' for a, t in self.toc)
        stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        body = "\n".join(self.parts)
        page = (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{_esc(self.title)}</title><style>{CSS}</style></head><body>"
            f'<h1>{_esc(self.title)}</h1><p class="meta">{_esc(self.subtitle)}</p>'
            f'<p class="meta">Written {stamp} by redcal. Units: mm and rad.</p>'
            f"<nav><ul>{toc}</ul></nav>\n{body}\n</body></html>\n"
        )
        path = self.out / filename
        write_bytes(page.encode("utf-8"), path)
        return path


# input checks -------------------------------------------------------------------------
def _need(data: object, keys: Sequence[str], source: str, kind: str, hint: str = "") -> None:
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a JSON object ({kind})")
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(
            f"{source}: not {kind}: missing {', '.join(repr(k) for k in missing)}"
            + (f"; {hint}" if hint else "")
        )


def check_result(data: object, source: str = "result") -> None:
    """Raise InputError unless ``data`` is a calibration result (``calibrate --json``)."""
    _need(
        data,
        ("model", "parameters", "free", "covariance"),
        source,
        "a calibration result",
        "identifiability analyses go to identify=, designs to design=",
    )
    params = data["parameters"]
    if not isinstance(params, list) or not all(
        isinstance(p, dict) and "name" in p and "estimate" in p for p in params
    ):
        raise InputError(
            f"{source}: 'parameters' must be a list of objects with 'name' and 'estimate'"
        )
    names = {p["name"] for p in params}
    free = data["free"]
    if not isinstance(free, list) or any(n not in names for n in free):
        raise InputError(f"{source}: 'free' must list names that appear in 'parameters'")
    try:
        cov = np.asarray(data["covariance"], float)
    except (TypeError, ValueError):
        raise InputError(f"{source}: 'covariance' is not a numeric matrix") from None
    if cov.shape != (len(free), len(free)) or not np.all(np.isfinite(cov)):
        raise InputError(
            f"{source}: 'covariance' must be a finite {len(free)} x {len(free)} matrix "
            f"(one row per free parameter), got shape {cov.shape}"
        )


def check_identify(data: object, source: str = "identify") -> None:
    """Raise InputError unless ``data`` is an identifiability analysis (``identify --json``)."""
    _need(
        data,
        ("parameters", "singular_values", "rank_threshold"),
        source,
        "an identifiability analysis",
        "calibration results go to result, designs to design=",
    )
    try:
        s = np.asarray(data["singular_values"], float)
    except (TypeError, ValueError):
        raise InputError(f"{source}: 'singular_values' is not a list of numbers") from None
    if s.ndim != 1 or len(s) != len(data["parameters"]):
        raise InputError(
            f"{source}: {len(s)} singular values for {len(data['parameters'])} parameters"
        )


def check_design(data: object, source: str = "design") -> None:
    if not isinstance(data, dict) or not data:
        raise InputError(f"{source}: expected a non-empty JSON object (a pose design)")
    if "singular_values" in data and "poses" not in data and "settings" not in data:
        raise InputError(
            f"{source}: this is an identifiability analysis, not a design; give it as identify="
        )


def _model(doc: dict | None, model: Mechanism | None = None) -> Mechanism | None:
    """The model a document came from, re-opened from its recorded spec and checked against
    its hash (InputError when that fails; a model that is Python code only when the caller
    gives it as ``model``); None for an older file naming no built-in model."""
    from redcal.estimation.mechanisms import BUILTIN
    from redcal.estimation.models import model_of_record

    if not doc:
        return None
    prov = doc.get("provenance") if isinstance(doc.get("provenance"), dict) else {}
    if prov.get("model_spec") is None and doc.get("model") not in BUILTIN:
        return None
    return model_of_record(doc, "report input", model)


def check_same_model(docs: dict[str, dict | None]) -> None:
    """InputError when the documents of one report (``{label: document}``) were made with
    different models: their recorded specs or model hashes differ."""
    seen: list[tuple[str, object, object]] = []
    for label, doc in docs.items():
        if not isinstance(doc, dict):
            continue
        prov = doc.get("provenance") if isinstance(doc.get("provenance"), dict) else {}
        spec, digest = prov.get("model_spec") or doc.get("model"), prov.get("model_hash")
        for other, o_spec, o_digest in seen:
            if (spec and o_spec and spec != o_spec) or (digest and o_digest and digest != o_digest):
                raise InputError(
                    f"{label}: made with model {spec} ({str(digest)[:12]}), but {other} with "
                    f"model {o_spec} ({str(o_digest)[:12]}); a report is of one model"
                )
        seen.append((label, spec, digest))


def reading_units(model: Mechanism) -> list[str]:
    """Units of the readings: the model's ``reading_units`` where it declares them, else the
    unit of the reading's zero-offset parameter (off_qx -> mm, off_q1 -> rad), else mm."""
    declared = getattr(model, "reading_units", None)
    if declared:
        return list(declared)
    units = {p.name: p.unit for p in model.parameters}
    out = []
    for name in model.reading_names:
        guess = [f"off_{name}", f"off_q{name[1:]}" if name.startswith("q") else ""]
        out.append(next((units[g] for g in guess if g in units), "mm"))
    return out


# sections -----------------------------------------------------------------------------
Z95 = float(stats.norm.ppf(0.975))


def _provenance(rep: Report, result: dict) -> None:
    prov = result.get("provenance")
    if not isinstance(prov, dict):
        rep.omit("Provenance", "the result carries no provenance")
        return
    rows = [(k, v) for k, v in prov.items() if k != "options"]
    opts = prov.get("options")
    if isinstance(opts, dict):
        rows.append(("options", json.dumps(opts, sort_keys=True, default=str)))
    rep.heading("Provenance")
    rep.table(
        "provenance",
        pd.DataFrame(rows, columns=["field", "value"]).astype(str),
        left=("field", "value"),
    )


def _calibration(rep: Report, result: dict, model: Mechanism | None) -> None:
    rep.section("Calibration")
    chi2, dof = result.get("chi2"), result.get("dof")
    line = (
        f"Model {result['model']}, forward-transform form {result.get('form', '?')}, "
        f"{result.get('method', 'batch')}; {result.get('n_poses', '?')} poses"
    )
    if isinstance(chi2, int | float) and isinstance(dof, int) and dof > 0:
        line += f"; chi-square {chi2:.2f} on {dof} dof (p = {stats.chi2.sf(chi2, dof):.3f})"
    if "converged" in result:
        line += f"; converged: {'yes' if result['converged'] else 'NO'}"
    if result.get("prior"):
        line += f"; prior: {result['prior']}"
    rep.text(line + ".")
    if result.get("excluded"):
        rep.text(
            "Poses excluded (their transforms did not converge): "
            + ", ".join(map(str, result["excluded"])),
            "note",
        )
    rows = []
    for p in result["parameters"]:
        free = bool(p.get("free", p["name"] in result["free"]))
        std = float(p.get("std") or 0.0)
        est = float(p["estimate"])
        rows.append(
            dict(
                parameter=p["name"],
                unit=p.get("unit", ""),
                nominal=p.get("nominal"),
                estimate=est,
                **{
                    "estimate - nominal": est - p["nominal"]
                    if p.get("nominal") is not None
                    else None
                },
                std=std if free else None,
                **{
                    "ci95 lower": est - Z95 * std if free else None,
                    "ci95 upper": est + Z95 * std if free else None,
                },
                status="free" if free else "fixed",
            )
        )
    frame = pd.DataFrame(rows)
    rep.table(
        "calibration",
        frame,
        "Calibrated geometry: estimate, standard deviation and 95% confidence "
        "interval (estimate ± 1.96 std); fixed parameters were held at the given value.",
        formats={
            "nominal": ".6g",
            "estimate": ".9f",
            "estimate - nominal": "+.3e",
            "std": ".3e",
            "ci95 lower": ".9f",
            "ci95 upper": ".9f",
        },
    )
    free = frame[frame["status"] == "free"]
    if len(free) and free["estimate - nominal"].notna().all():
        rep.figure(
            "estimates",
            figures.estimates(
                list(free["parameter"]),
                free["estimate - nominal"].to_numpy(float),
                Z95 * free["std"].to_numpy(float),
                list(free["unit"]),
            ),
            "Estimated deviation from nominal of each free parameter, with its 95% interval.",
        )
    _provenance(rep, result)


def _noise(rep: Report, result: dict) -> None:
    """Variance components: estimated sigma per reading group against the configured."""
    noise = result.get("noise")
    if not noise:
        rep.omit("Reading noise", "the noise was not estimated (calibrate --estimate-noise)")
        return
    rep.heading("Reading noise (variance components)")
    rows = [
        dict(
            group=g,
            sigma=v["sigma"],
            ci_lower=None if v["ci"] is None else v["ci"][0],
            ci_upper=None if v["ci"] is None else v["ci"][1],
            configured=v["configured"],
            ratio=v["sigma"] / v["configured"],
            redundancy=v["redundancy"],
            effective_dof=v["dof"],
            held="yes" if v.get("held") else "no",
        )
        for g, v in noise["groups"].items()
    ]
    rep.table("noise", pd.DataFrame(rows), left=("group",))
    rep.text(
        f"Estimated by iterative variance-component estimation (REML fixed point, "
        f"{noise['iterations']} iterations, {noise['n_poses']} poses"
        + (", inliers of the robust fit only" if noise.get("inliers_only") else "")
        + f"); {noise.get('level', 0.95):.0%} intervals from chi-square with the effective "
        "dof. A held group is not determined by the data and stays at its configured noise "
        "(no interval). The parameter covariance above is under the estimated noise."
    )
    for p in noise.get("problems") or []:
        rep.text(f"Warning: {p}.", "note")


def _uncertainty(rep: Report, result: dict) -> None:
    """Linear against bootstrap / profile-likelihood std and intervals per parameter."""
    unc = result.get("uncertainty")
    if not unc:
        return
    rep.heading(f"Uncertainty beyond the linear covariance ({unc['method']})")
    frame = pd.DataFrame(unc["parameters"])
    rep.table("uncertainty", frame, left=("parameter",))
    if unc.get("disagree"):
        rep.text(
            "Linear and "
            + unc["method"]
            + " std disagree by more than 20% on: "
            + ", ".join(unc["disagree"])
            + ". The linear covariance is not to be trusted there.",
            "note",
        )
    else:
        rep.text(f"Linear and {unc['method']} std agree within 20% on every parameter.")


def _correlation(rep: Report, result: dict | None, identify: dict | None) -> None:
    if result is not None:
        names = list(result["free"])
        corr = result.get("correlation")
        cov = np.asarray(result["covariance"], float)
        if corr is None:
            d = np.sqrt(np.diag(cov))
            corr = cov / np.outer(d, d)
        title, what = "Correlation of the estimates", "calibration result's marginal covariance"
    elif identify is not None and identify.get("correlation") is not None:
        names, corr = list(identify["parameters"]), identify["correlation"]
        title, what = (
            "Predicted correlation",
            "identifiability analysis (pseudo-inverse where rank deficient)",
        )
    else:
        rep.omit(
            "Correlation",
            "needs a calibration result or an identifiability analysis with correlations",
        )
        return
    corr = np.asarray(corr, float)
    rep.section("Correlation")
    rep.figure(
        "correlation",
        figures.correlation(names, corr, title),
        f"Correlation coefficients from the {what}.",
    )
    off = np.abs(corr - np.diag(np.diag(corr)))
    if off.size > 1 and np.nanmax(off) > 0:
        i, j = np.unravel_index(np.nanargmax(off), off.shape)
        rep.text(f"Strongest correlation: {names[i]} with {names[j]}, {corr[i, j]:+.3f}.")
    frame = pd.DataFrame(corr, columns=names)
    frame.insert(0, "parameter", names)
    rep.table("correlation", frame, formats={n: "+.3f" for n in names})


def _identifiability(rep: Report, ident: dict) -> None:
    rep.section("Identifiability and observability")
    names = list(ident["parameters"])
    s = np.asarray(ident["singular_values"], float)
    rt = float(ident["rank_threshold"])
    wt = float(ident.get("weak_threshold", 1.0))
    scaling = str(ident.get("scaling", "tolerance"))
    rank = int(ident.get("rank", int(np.sum(s > rt))))
    n_poses = ident.get("n_poses", "?")
    verdict = "full rank" if rank == len(names) else "RANK DEFICIENT"
    rep.markup(
        f"<p>{_esc(n_poses)} poses, {len(names)} parameters, column scaling "
        f"<code>{_esc(scaling)}</code>: rank "
        f'<span class="{"ok" if rank == len(names) else "bad"}">'
        f"{rank} of {len(names)} ({verdict})</span>. "
        f"Rank threshold {rt:.3g} (relative precision of H times the largest singular value); "
        f"weak threshold {wt:g}: a combination below it is determined by the data less well "
        f"than by one {_esc(scaling)} unit.</p>"
    )
    rep.figure(
        "singular_values",
        figures.singular_values(s, rt, wt, scaling),
        "Singular values of J = [W H_k D]_k (rows whitened by Sigma_as^-1/2, columns scaled).",
    )
    rep.table(
        "singular_values",
        pd.DataFrame(
            {
                "index": np.arange(1, len(s) + 1),
                "singular value": s,
                "class": [
                    "not identifiable" if v <= rt else "weak" if v < wt else "identifiable"
                    for v in s
                ],
                "predicted std of the direction [scale units]": [
                    1 / v if v > rt else np.inf for v in s
                ],
            }
        ),
        formats={"singular value": ".4e", "predicted std of the direction [scale units]": ".3e"},
    )

    rep.heading("Unidentifiable and weak directions")
    null, weak = ident.get("null_combinations") or [], ident.get("weak_combinations") or []
    statements = ident.get("null_statements") or []
    if statements:
        rep.text(
            "Not identifiable (no reading can tell these apart; frame gauges named, then each "
            "dependent parameter with what it cannot be told apart from):"
        )
        rep.items(statements)
    elif null:
        rep.text(
            "Not identifiable (no information in the data along these parameter combinations):"
        )
        rep.items(null)
    else:
        rep.text(
            "No unidentifiable direction: every combination of the parameters is seen by the data.",
            "ok",
        )
    if weak:
        rep.text("Weak (identifiable, but with a predicted std above one scale unit):")
        rep.items(weak)
    else:
        rep.text("No weak direction.")
    dep = ident.get("dependent_parameters") or []
    if dep:
        rep.text(
            f"Fix (or give a prior on) {', '.join(dep)}; base parameters: "
            f"{', '.join(ident.get('base_parameters') or [])}."
        )
    regroup = ident.get("regrouping") or {}
    if regroup:
        rep.text("With those fixed, each base parameter identifies a combination:")
        rep.items(
            [
                f"{b} + " + " + ".join(f"{c:+.4g} ({d} - {d}_fixed)" for d, c in terms.items())
                for b, terms in regroup.items()
            ]
        )
    table = [{"combination": c, "kind": "not identifiable"} for c in null]
    table += [{"combination": c, "kind": "weak"} for c in weak]
    if table:
        rep.table("directions", pd.DataFrame(table), left=("combination", "kind"))

    std, verdicts = ident.get("std"), ident.get("verdicts") or {}
    if std is not None:
        scale = ident.get("scale") or [None] * len(names)
        rep.heading("Predicted standard deviations")
        rep.table(
            "predicted_std",
            pd.DataFrame(
                {
                    "parameter": names,
                    "scale": scale,
                    "predicted std": [np.inf if v is None else float(v) for v in std],
                    "verdict": [verdicts.get(n, "") for n in names],
                }
            ),
            "Predicted std from the information matrix (∞: touches an unidentifiable direction).",
            formats={"predicted std": ".3e", "scale": ".3g"},
        )

    idx = ident.get("indices") or {}
    if idx:
        meaning = {
            "O1": "(s_1 ... s_L)^(1/L) / sqrt(m): mean information per pose",
            "O2": "s_L / s_1: inverse condition number",
            "O3": "s_L: smallest singular value (worst direction)",
            "O4": "s_L^2 / s_1: noise amplification index",
            "O5": "1 / sum(1 / s_i)",
        }
        rep.heading("Observability indices")
        rep.table(
            "indices",
            pd.DataFrame(
                {
                    "index": list(idx),
                    "value": [float(v) for v in idx.values()],
                    "definition (s_i singular values of J, m poses)": [
                        meaning.get(k, "") for k in idx
                    ],
                }
            ),
            formats={"value": ".4e"},
            left=("definition (s_i singular values of J, m poses)",),
        )
        cn = ident.get("condition_number")
        if cn is not None:
            rep.text(f"Condition number s_1 / s_L: {_fmt(cn)}.")


def _residuals(rep: Report, result: dict, model: Mechanism | None) -> None:
    res = result.get("residuals")
    if not isinstance(res, dict) or not res.get("whitened"):
        rep.omit("Residuals", "the result carries no per-pose residuals")
        return
    W = np.asarray(res["whitened"], float)
    K = len(W)
    pose = [str(p) for p in res.get("pose", range(K))]
    cols = (result.get("readings") or {}).get("columns") or (
        list(model.reading_names) if model else [f"q{j + 1}" for j in range(W.shape[1])]
    )
    chi2_k = np.asarray(res.get("chi2") or np.sum(W**2, axis=1), float)
    dof = int(result.get("dof", 0))
    r = (
        model.redundancy
        if model is not None
        else max(1, round((dof + len(result["free"])) / max(K, 1)))
    )
    rep.section("Residuals")
    total = float(result.get("chi2", np.sum(chi2_k)))
    if dof > 0:
        lo, hi = stats.chi2.ppf([0.025, 0.975], dof)
        inside = lo <= total <= hi
        rep.markup(
            f"<p>Chi-square of the fit {total:.2f} on {dof} degrees of freedom (poses × redundancy "
            f"{r} + prior terms − free parameters); "
            f"95% band of chi-square({dof}): [{lo:.1f}, {hi:.1f}]: "
            f'<span class="{"ok" if inside else "bad"}">'
            f"{'inside' if inside else 'outside'}</span>. "
            f"Ratio chi-square / dof = {total / dof:.3f} (1 when the noise model is right).</p>"
        )
    rep.figure(
        "residuals",
        figures.residuals(pose, W, cols, chi2_k, dof / K if dof > 0 else r, r),
        "Whitened residuals W Δq_k of each pose (unit std under the noise model) and each pose's "
        "chi-square.",
    )
    frame = pd.DataFrame(W, columns=[f"{c} [std]" for c in cols])
    frame.insert(0, "pose", pose)
    frame["chi2"] = chi2_k
    weights = res.get("weights")
    if weights is not None:
        frame["weight"] = np.asarray(weights, float)
    rep.table(
        "residuals",
        frame,
        formats={c: "+.3f" for c in frame.columns if c != "pose"} | {"chi2": ".3f"},
    )
    if weights is None:
        rep.omit("Robust weights", "no robust loss was used")
        return
    rep.heading("Robust weights")
    loss = ((result.get("options") or {}).get("robust")) or None
    rep.figure(
        "weights",
        figures.weights(pose, np.asarray(weights, float), loss),
        "IRLS weight of each pose at the estimate (1: full weight).",
    )
    down = result.get("downweighted") or {}
    if isinstance(down, dict):  # id -> weight
        listed = ", ".join(f"{i} (weight {w:.3f})" for i, w in down.items())
    else:  # older result files: ids only
        listed = ", ".join(map(str, down))
    rep.text(f"Poses with less than half weight ({len(down)}): {listed or 'none'}.")


def _geometry(result: dict, model: Mechanism) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    known = {
        p["name"]: float(p["estimate"])
        for p in result["parameters"]
        if p["name"] in model.parameter_names
    }
    g = model.geometry(known)
    free = model.index(list(result["free"]))
    return g, free, np.asarray(result["covariance"], float)


def _settings(result: dict, model: Mechanism) -> np.ndarray | None:
    readings = result.get("readings")
    if not isinstance(readings, dict) or not readings.get("values"):
        return None
    cols = list(readings.get("columns") or model.reading_names)
    values = np.asarray(readings["values"], float)
    if any(a not in cols for a in model.actuator_names):
        return None
    return values[:, [cols.index(a) for a in model.actuator_names]]


def _axis_labels(model: Mechanism) -> list[str]:
    units = reading_units(model)
    return [f"{n} [{u}]" for n, u in zip(model.actuator_names, units, strict=False)]


def _poses(rep: Report, result: dict, model: Mechanism | None) -> np.ndarray | None:
    if model is None:
        rep.omit("Pose layout", f"model {result['model']!r} could not be re-opened")
        return None
    q_a = _settings(result, model)
    if q_a is None:
        rep.omit("Pose layout", "the result carries no readings")
        return None
    g, _, _ = _geometry(result, model)
    rep.section("Pose layout and tool-point path")
    tool = None
    if model.tool is not None:
        tool = tool_points(model, q_a, g).t
    labels = [f"tool point {c} [mm]" for c in "xyz"]
    rep.text(
        f"{len(q_a)} poses. The tool point is the model's point of interest ("
        + ("the apex, read by sensors sx, sy, sz" if model.name == "tetra2dof" else "see the model")
        + "), "
        "computed by the forward kinematics at the estimated geometry."
    )
    rep.figure(
        "poses",
        figures.pose_layout(q_a, _axis_labels(model), tool, labels, model.actuator_ranges),
        "Left: actuator settings, numbered in pose order. Right: the tool point's path in W.",
    )
    frame = pd.DataFrame(q_a, columns=_axis_labels(model))
    pose = (result.get("residuals") or {}).get("pose")
    frame.insert(
        0, "pose", pose if pose and len(pose) == len(q_a) else [str(i) for i in range(len(q_a))]
    )
    if tool is not None:
        for j in range(tool.shape[1]):
            frame[labels[j]] = tool[:, j]
    rep.table("poses", frame, formats={c: ".6f" for c in frame.columns if c != "pose"})
    return q_a


def _std_map(
    rep: Report, result: dict, model: Mechanism | None, q_a: np.ndarray | None, n: int
) -> None:
    if model is None or model.tool is None or model.n_a != 2:
        why = (
            "the model is not built in"
            if model is None
            else "the model declares no tool point"
            if model.tool is None
            else "the map needs exactly two actuators"
        )
        rep.omit("Predicted tool-point std map", why)
        return
    g, free, cov = _geometry(result, model)
    smap = std_map(model, g, free, cov, n=n)
    rep.section("Predicted tool-point accuracy over the workspace")
    finite = smap.norm[np.isfinite(smap.norm)]
    rep.text(
        "For each actuator setting of a grid over the reference ranges, the tool point's "
        "sensitivity to the geometry D = T_p L+ + T_g (free parameters only) propagates the "
        "calibrated covariance C: "
        "std = sqrt(diag(D C D^T)); the map shows the norm of the x, y, z stds. "
        + (f"Range {finite.min():.3e} to {finite.max():.3e} mm." if len(finite) else "")
    )
    rep.figure(
        "tool_std_map",
        figures.std_map(
            smap.axes,
            smap.norm,
            _axis_labels(model),
            q_a,
            "apex" if model.name == "tetra2dof" else "tool point",
        ),
        "Predicted tool-point position std after calibration (norm, mm), "
        "calibration poses overlaid.",
    )
    grid = smap.settings
    frame = pd.DataFrame(grid, columns=_axis_labels(model))
    frame["tool std norm [mm]"] = smap.norm.ravel()
    rep.csv("tool_std_map", frame)
    rep.markup('<p class="files">grid values: <code>tool_std_map.csv</code></p>')


def _history(rep: Report, result: dict, model: Mechanism | None) -> None:
    hist = result.get("history")
    if not hist:
        rep.omit("Online history", "not an online run (the result has no history)")
        return
    names = list(result["free"])
    try:
        n = np.array([h["n"] for h in hist], float)
        est = np.array([h["estimate"] for h in hist], float).reshape(len(hist), -1)
        # std is None before the first update that has a covariance: NaN, left blank
        blank = [np.nan] * len(names)
        std = np.array([blank if h.get("std") is None else h["std"] for h in hist], float)
        std = std.reshape(len(hist), -1)
    except (KeyError, TypeError, ValueError) as exc:
        rep.omit("Online history", f"the history is not a list of {{n, estimate, std}} ({exc})")
        return
    if est.shape[1] != len(names) or std.shape != est.shape:
        rep.omit(
            "Online history",
            f"history entries have {est.shape[1]} values for {len(names)} free parameters",
        )
        return
    units = {p["name"]: p.get("unit", "") for p in result["parameters"]}
    final = {p["name"]: float(p["estimate"]) for p in result["parameters"]}
    rep.section("Online calibration history")
    rep.text(f"{len(hist)} updates, from {int(n[0])} to {int(n[-1])} poses.")
    rep.figure(
        "history",
        figures.history(
            n,
            est,
            std,
            names,
            [units.get(k, "") for k in names],
            np.array([final[k] for k in names]),
        ),
        "Estimate ± 1 std of each free parameter after each update; dotted: the final estimate.",
    )
    rows = [
        dict(n=int(n[i]), parameter=k, estimate=est[i, j], std=std[i, j])
        for i in range(len(n))
        for j, k in enumerate(names)
    ]
    frame = pd.DataFrame(rows)
    rep.csv("history", frame)
    rep.markup('<p class="files">table: <code>history.csv</code></p>')


# design -----------------------------------------------------------------------------
SETTINGS_KEYS = ("poses", "settings", "q_a", "actuator_settings", "design")


def _design_settings(design: dict, model: Mechanism | None) -> tuple[np.ndarray, list[str]] | None:
    names = list(design.get("actuator_names") or (model.actuator_names if model else []))
    for key in SETTINGS_KEYS:
        v = design.get(key)
        if isinstance(v, dict) and v and all(isinstance(c, list) for c in v.values()):  # columns
            cols = [c for c in (names or list(v)) if c in v]
            if cols:
                return np.column_stack([np.asarray(v[c], float) for c in cols]), cols
        if isinstance(v, list) and v:
            if all(isinstance(r, dict) for r in v):
                cols = [c for c in (names or list(v[0])) if c in v[0]]
                if cols:
                    return np.array([[float(r[c]) for c in cols] for r in v]), cols
            try:
                arr = np.asarray(v, float)
            except (TypeError, ValueError):
                continue
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.ndim == 2:
                cols = (
                    names
                    if len(names) == arr.shape[1]
                    else [f"actuator {j + 1}" for j in range(arr.shape[1])]
                )
                return arr, cols
    return None


def _scalar(v: object) -> bool:
    return v is None or isinstance(v, str | int | float | bool)


def _design(rep: Report, design: dict, model: Mechanism | None = None) -> None:
    rep.section("Pose design")
    model = _model(design, model)
    scalars = [(k, v) for k, v in design.items() if _scalar(v)]
    if scalars:
        rep.table(
            "design_summary",
            pd.DataFrame(
                {"field": [k for k, _ in scalars], "value": [_fmt(v) for _, v in scalars]}
            ),
            left=("field", "value"),
        )
    found = _design_settings(design, model)
    if found is None:
        rep.text(
            "The design names no actuator settings (looked for: " + ", ".join(SETTINGS_KEYS) + ").",
            "note",
        )
    else:
        q_a, cols = found
        w = design.get("weights")
        w = np.asarray(w, float) if isinstance(w, list) and len(w) == len(q_a) else None
        units = dict(zip(model.actuator_names, reading_units(model), strict=False)) if model else {}
        labels = [f"{c} [{units[c]}]" if c in units else c for c in cols]
        ranges = model.actuator_ranges if model is not None and q_a.shape[1] == model.n_a else None
        tool = None
        if model is not None and model.tool is not None and q_a.shape[1] == model.n_a:
            tp = tool_points(model, q_a, model.nominal)
            tool = tp.t if tp.converged.all() else None
        rep.figure(
            "design_poses",
            figures.pose_layout(
                q_a,
                labels,
                tool,
                [f"tool point {c} [mm]" for c in "xyz"],
                ranges,
                "Designed poses in actuator space",
                w,
            ),
            "The design's actuator settings"
            + (" and the tool-point path at nominal geometry" if tool is not None else "")
            + ".",
        )
        frame = pd.DataFrame(q_a, columns=labels)
        if w is not None:
            frame["weight"] = w
        rep.table("design_poses", frame, formats={c: ".6g" for c in frame.columns})
    done = set(SETTINGS_KEYS) | {"weights"} | _design_parameters(rep, design)
    for key, v in design.items():
        if key in done or _scalar(v):
            continue
        frame = _as_frame(v)
        if frame is not None:
            rep.heading(key.replace("_", " "))
            rep.table(f"design_{_slug(key)}", frame)


def _design_parameters(rep: Report, design: dict) -> set[str]:
    """One table of everything the design gives per parameter (lists as long as its
    'parameters', objects keyed by them); returns the keys it used."""
    names = design.get("parameters")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        return set()
    columns: dict[str, list] = {}
    for key, v in design.items():
        if key == "parameters":
            continue
        if isinstance(v, list) and len(v) == len(names) and all(_scalar(x) for x in v):
            columns[key] = v
        elif isinstance(v, dict) and set(v) == set(names) and all(_scalar(x) for x in v.values()):
            columns[key] = [v[n] for n in names]
    if not columns:
        return set()
    rep.heading("Per parameter")
    frame = pd.DataFrame({"parameter": names, **columns})
    rep.table("design_parameters", frame, left=("parameter",))
    return {"parameters", *columns}


def _flatten(v: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k, x in v.items():
        if isinstance(x, dict):
            out.update(_flatten(x, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = x if _scalar(x) else json.dumps(x)[:200]
    return out


def _slug(key: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in key)[:40]


def _as_frame(v: object) -> pd.DataFrame | None:
    """A table from a JSON value: an object (of scalars, of objects, or nested: flattened to
    dotted fields), a list of objects, or a list of scalars (anything else is not shown)."""
    if isinstance(v, dict) and v:
        if all(_scalar(x) for x in v.values()):
            return pd.DataFrame({"field": list(v), "value": [_fmt(x) for x in v.values()]})
        if all(isinstance(x, dict) for x in v.values()):
            rows = [
                {"name": k, **{c: (_fmt(y) if not _scalar(y) else y) for c, y in x.items()}}
                for k, x in v.items()
            ]
            return pd.DataFrame(rows)
        flat = _flatten(v)
        return pd.DataFrame({"field": list(flat), "value": [_fmt(x) for x in flat.values()]})
    if isinstance(v, list) and v:
        if all(isinstance(x, dict) for x in v):
            return pd.DataFrame(
                [{c: (y if _scalar(y) else json.dumps(y)) for c, y in x.items()} for x in v]
            )
        if all(_scalar(x) for x in v):
            return pd.DataFrame({"value": v})
    return None


# held-out validation and model selection ----------------------------------------------
def check_validation(data: object, source: str = "validation") -> None:
    _need(
        data,
        ("rmse", "max", "nominal_rmse", "coverage_95", "chi2", "dof", "per_pose"),
        source,
        "a held-out validation (validate --json)",
    )


def check_comparison(data: object, source: str = "comparison") -> None:
    _need(data, ("candidates", "choice", "verdict"), source, "a model comparison (compare --json)")


def _validation(rep: Report, val: dict) -> None:
    units = val.get("units") or ["mm"]
    unit = units[0] if len(set(units)) == 1 else "reading unit"
    rep.section("Held-out validation")
    dof, chi2 = int(val["dof"]), float(val["chi2"])
    lo, hi = stats.chi2.ppf([0.025, 0.975], dof)
    inside = lo <= chi2 <= hi
    cov = float(val["coverage_95"])
    rep.markup(
        f"<p>{int(val.get('n_poses', 0))} held-out poses, predicted from their actuator "
        "readings by the forward kinematics. Each pose's predicted error covariance is "
        "C<sub>k</sub> = D<sub>k</sub> Σ<sub>g</sub> D<sub>k</sub><sup>T</sup> + Σ<sub>s</sub> + "
        "S<sub>k</sub> Σ<sub>a</sub> S<sub>k</sub><sup>T</sup> (calibration covariance plus "
        f"reading noise). Coverage of the predicted 95% regions: <b>{cov:.3f}</b> (0.95 when "
        f"the calibration's covariance and noise model are right). Chi-square of the held-out "
        f"errors {chi2:.2f} on {dof} dof (ratio {chi2 / dof:.3f}); 95% band "
        f"[{lo:.1f}, {hi:.1f}]: "
        f'<span class="{"ok" if inside else "bad"}">{"inside" if inside else "outside"}</span>.'
        "</p>"
    )
    base = val.get("baseline", "nominal")  # files before the baseline was named: nominal
    again = "calibrated, re-registered"
    rows = [("calibrated", val["rmse"], val["max"])]
    if val.get("registered_rmse") is not None:
        rows.append((again, val["registered_rmse"], val["registered_max"]))
    summary = pd.DataFrame(
        rows + [(base, val["nominal_rmse"], val.get("nominal_max"))],
        columns=["geometry", f"rmse [{unit}]", f"max [{unit}]"],
    )
    rep.table("validation_summary", summary, formats={c: ".4e" for c in summary.columns[1:]})
    points = val.get("points") or {}
    if points:
        nominal = val.get("nominal_points") or {}
        registered = val.get("registered_points") or {}
        frame = pd.DataFrame(
            [
                (name, geometry, f["rmse"], f["max"])
                for name in points
                for geometry, f in (
                    ("calibrated", points[name]),
                    (again, registered.get(name)),
                    (base, nominal.get(name)),
                )
                if f is not None
            ],
            columns=["point", "geometry", f"rmse [{unit}]", f"max [{unit}]"],
        )
        rep.table(
            "validation_points",
            frame,
            caption="Per tracked point: RMSE and max of the error norm (the distance)",
            formats={c: ".4e" for c in frame.columns[2:]},
        )
    axis = val.get("per_axis")
    if isinstance(axis, dict) and axis:
        frame = pd.DataFrame([dict(sensor=k, **v) for k, v in axis.items()])
        rep.table(
            "validation_per_axis",
            frame,
            caption="Per sensor: calibrated errors, predicted std (mean over poses), nominal ones",
            formats={c: ".4e" for c in frame.columns if c not in ("sensor", "unit")},
        )
    per = pd.DataFrame(val["per_pose"])
    if {"error_norm", "nominal_error_norm", "mahalanobis2"} <= set(per.columns):
        rep.figure(
            "heldout",
            figures.heldout(
                per["pose"].astype(str).tolist(),
                per["error_norm"].to_numpy(float),
                per["nominal_error_norm"].to_numpy(float),
                per["mahalanobis2"].to_numpy(float),
                float(val.get("coverage_threshold", stats.chi2.ppf(0.95, 1))),
                unit,
            ),
            "Top: error norm of each held-out pose, calibrated and nominal. Bottom: "
            "e_k^T C_k^-1 e_k against the 95% point of chi-square(n_s).",
        )
    rep.table(
        "validation_per_pose",
        per,
        formats={c: ".3e" for c in per.columns if c not in ("pose", "inside_95")},
    )


def _comparison(rep: Report, cmp: dict) -> None:
    rep.section("Model selection")
    crit = cmp.get("criteria") or {}
    rep.text(
        f"AIC = {crit.get('aic', 'chi2 + 2k')}, BIC = {crit.get('bic', 'chi2 + k ln K')}, for the "
        "Gaussian likelihood with known noise (constant terms dropped). Rule: "
        f"{crit.get('rule', 'smallest BIC')}. Cross-validation: "
        + (
            f"{cmp['cv_folds']} folds by pose, seed {cmp.get('cv_seed')}."
            if cmp.get("cv_folds")
            else "none."
        )
    )
    cols = [
        "candidate",
        "k",
        "status",
        "rank",
        "condition",
        "chi2",
        "dof",
        "chi2_per_dof",
        "pvalue",
        "aic",
        "bic",
        "d_aic",
        "d_bic",
        "cv_rmse",
    ]
    frame = pd.DataFrame([{c: r.get(c) for c in cols} for r in cmp["candidates"]], columns=cols)
    rep.table(
        "comparison",
        frame,
        formats={
            "condition": ".3g",
            "chi2": ".2f",
            "dof": ".0f",
            "chi2_per_dof": ".3f",
            "pvalue": ".3g",
            "aic": ".2f",
            "bic": ".2f",
            "d_aic": ".2f",
            "d_bic": ".2f",
            "cv_rmse": ".4e",
        },
    )
    ok = frame["status"] == "ok"
    if ok.any():
        f = frame[ok]
        rep.figure(
            "comparison",
            figures.candidates(
                f["candidate"].tolist(),
                f["d_bic"].to_numpy(float),
                f["d_aic"].to_numpy(float),
                np.nan_to_num(f["cv_rmse"].to_numpy(float)),
                str(cmp.get("unit", "mm")),
            ),
            "BIC and AIC of each identifiable candidate above the best one, and its "
            "cross-validated RMSE.",
        )
    noise = cmp.get("noise")
    if isinstance(noise, dict) and isinstance(noise.get("groups"), dict):
        rep.text(
            f"Compared at the reading noise estimated with '{noise.get('candidate')}' (the "
            "largest identifiable candidate): "
            + ", ".join(
                f"{g} sigma {_fmt(d.get('sigma'))} (configured {_fmt(d.get('configured'))})"
                for g, d in noise["groups"].items()
            )
            + "."
        )
    verdict = str(cmp.get("verdict", ""))
    rep.markup('<p class="note">' + "<br>".join(_esc(v) for v in verdict.splitlines()) + "</p>")
    free = pd.DataFrame(
        [
            dict(candidate=r["candidate"], free=" ".join(r.get("free") or []))
            for r in cmp["candidates"]
        ]
    )
    rep.table("comparison_sets", free, left=("candidate", "free"))


# entry point --------------------------------------------------------------------------
def write_report(
    out_dir: str | Path,
    result: dict | None = None,
    identify: dict | None = None,
    design: dict | None = None,
    map_grid: int = 41,
    validation: dict | None = None,
    comparison: dict | None = None,
    model: Mechanism | None = None,
) -> Path:
    """Write the report of a calibration result, an identifiability analysis and/or a pose
    design into ``out_dir``; returns the path of the HTML file (``report.html``).

    Each input is the JSON document (as a dict) that ``redcal calibrate|identify|design
    --json`` writes. ``map_grid`` is the size of the workspace grid of the std map. The inputs
    must be of one model; ``model`` is the user's own, needed when the recorded one is Python
    code (a document never runs code by itself)."""
    if all(d is None for d in (result, identify, design, validation, comparison)):
        raise InputError(
            "write_report needs a result, an identifiability analysis, a design, a validation "
            "or a comparison"
        )
    if validation is not None:
        check_validation(validation)
    if comparison is not None:
        check_comparison(comparison)
    if result is not None:
        check_result(result)
    if identify is not None:
        check_identify(identify)
    if design is not None:
        check_design(design)
    check_same_model(
        {
            "the result": result,
            "the identifiability analysis": identify,
            "the design": design,
            "the validation": validation,
        }
    )
    inputs = (result, identify, design, validation, comparison)
    name = next((d.get("model") for d in inputs if d and d.get("model")), None)
    what = [
        w
        for w, d in (
            ("calibration", result),
            ("identifiability", identify),
            ("design", design),
            ("validation", validation),
            ("model selection", comparison),
        )
        if d
    ]
    rep = Report(out_dir, f"redcal report{f': {name}' if name else ''}", " · ".join(what))
    given = model
    model = _model(result, given)

    if result is not None:
        _calibration(rep, result, model)
        _noise(rep, result)
        _uncertainty(rep, result)
    else:
        rep.omit("Calibration", "no calibration result given")
    _correlation(rep, result, identify)
    if identify is not None:
        _identifiability(rep, identify)
    else:
        rep.omit(
            "Identifiability and observability", "no identifiability analysis given (--identify)"
        )
    if result is not None:
        _residuals(rep, result, model)
        q_a = _poses(rep, result, model)
        _std_map(rep, result, model, q_a, map_grid)
        _history(rep, result, model)
    if design is not None:
        _design(rep, design, given)
    else:
        rep.omit("Pose design", "no design given (--design)")
    if validation is not None:
        _validation(rep, validation)
    if comparison is not None:
        _comparison(rep, comparison)
    return rep.write()
