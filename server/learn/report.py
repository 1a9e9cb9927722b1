"""Run reports: one self-contained HTML file per run, and a side-by-side comparison of runs.

Torch-free (numpy and matplotlib): it reads what training and evaluation wrote into the run
folder (config.json, progress.jsonl, train_summary.json, metrics.json, predictions.npz, export
card). Outputs: ``report.html`` and ``plots/<figure>.{svg,pdf,png}`` with ``plots/figures.json``
(titles and captions) in the run folder; compare writes ``<name>.html``, ``.json``, ``.csv``, ``.md`` (Tables 2 and 3
beside the paper's) and the overlaid figures in ``<name>-figures/`` where it is told.
"""

from __future__ import annotations

import csv
import hashlib
import json
from html import escape
from pathlib import Path
from typing import Any

import numpy as np

from server.learn import figures as F
from server.learn import metrics as M
from server.learn import paper_tables as P
from server.plots import figure_html, write_figures

CSS = """body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}table{border-collapse:collapse;margin:1em 0}
td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}th{background:#f4f4f4}td:first-child,th:first-child{text-align:left}
figure{margin:1.5em 0}figure svg{max-width:100%;height:auto}figcaption{color:#444;font-size:.9em;max-width:46em}
code{background:#f4f4f4;padding:1px 4px}.muted{color:#595959}"""


def _json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def collect(run_dir: str | Path) -> dict[str, Any]:
    """Everything a report shows, from the run folder's files."""
    run_dir = Path(run_dir)
    epochs: dict[int, dict[str, Any]] = {}
    steps: list[dict[str, Any]] = []
    start: dict[str, Any] | None = None
    path = run_dir / "progress.jsonl"
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                continue
            if ev.get("type") == "epoch":
                epochs[ev["epoch"]] = ev
            elif ev.get("type") == "step":
                steps.append(ev)
            elif ev.get("type") == "start" and start is None:
                start = ev
    preds = None
    if (run_dir / "predictions.npz").exists():
        with np.load(run_dir / "predictions.npz") as z:
            preds = {k: z[k] for k in z.files}
    return {"run": run_dir.name, "config": _json(run_dir / "config.json") or {}, "summary": _json(run_dir / "train_summary.json"),
            "metrics": _json(run_dir / "metrics.json"), "card": _json(run_dir / "export" / "model_card.json"),
            "epochs": [epochs[k] for k in sorted(epochs)], "steps": steps, "start": start, "predictions": preds,
            "closedloop": _json(run_dir / "closedloop.json"), "dagger": _json(run_dir / "dagger.json"),
            "scored_on": _scored_on(run_dir)}


def _scored_on(run_dir: Path) -> list[dict[str, Any]]:
    """The run's scores on other datasets (``steerlab eval RUN --on DATASET``), by dataset id; a
    file that cannot be read or lacks the scores is left out."""
    out = []
    for p in sorted((run_dir / M.SCORED_ON_DIR).glob("*.json")):
        d = _json(p)
        if isinstance(d, dict) and isinstance(d.get("scores"), dict) and isinstance(d.get("dataset"), dict):
            out.append(d)
    return out


def _table(headers: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return escape("" if v is None else str(v))

    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _scores(m: dict[str, Any], row: dict[str, Any]) -> list[Any]:
    """MAE, RMSE, MedAE (x10^3), VS (R^2), explained variance and precision of one Table 2/3 row.

    A metrics.json of scoring version 1 has no R^2 (its "variance_score" was explained variance,
    computed under autocast): VS stays empty and the precision cell says to rescore.
    """
    errors = [1e3 * row["mae"], 1e3 * row["rmse"], 1e3 * row["medae"]]
    if M.scoring_version(m) < 2:
        amp = (m.get("inference") or {}).get("amp", "?")
        return [*errors, None, row.get("variance_score"), f"{amp}, old scoring: rescore with steerlab eval"]
    return [*errors, row["vs_r2"], row["explained_variance"], row["precision"]]


def _timing(m: dict[str, Any]) -> list[Any]:
    """Forward mean / median, end-to-end mean / median (ms) and where and how they were timed."""
    inf = m["inference"]
    if "forward" not in inf:  # scoring version 1: the forward median only
        return [None, inf["median_ms"], None, None, f"{inf['name']} ({inf['amp']}, {inf['runs']} runs)"]
    return [inf["forward"]["mean_ms"], inf["forward"]["median_ms"], inf["end_to_end"]["mean_ms"], inf["end_to_end"]["median_ms"],
            f"{inf['name']} ({inf['precision']}, {inf['runs']} runs)"]


def table2_rows(m: dict[str, Any], label: str) -> list[list[Any]]:
    return [[label, *_scores(m, m["modes"]["both"]), *_timing(m)]]


def table3_rows(m: dict[str, Any], label: str) -> list[list[Any]]:
    names = {"color": "Color images", "depth": "Depth images"}
    return [[label, names[k], space, *_scores(m, block[k])] for space, block in M.ablation_blocks(m).items() for k in ("color", "depth")]


T2 = ["Net", "MAE ×10³", "RMSE ×10³", "MedAE ×10³", "VS (R²)", "explained var.", "precision", "inference ms mean (forward)",
      "inference ms median (forward)", "end-to-end ms mean", "end-to-end ms median", "timed on (batch 5)"]
T3 = ["Net", "Test type", "zeroed in", "MAE ×10³", "RMSE ×10³", "MedAE ×10³", "VS (R²)", "explained var.", "precision"]


def scoring_notes(m: dict[str, Any]) -> list[str]:
    """Sentences saying exactly what the tables of one metrics.json hold."""
    if M.scoring_version(m) < 2:
        return ["Scored by an older steerlab: its variance score was explained variance, not R², and it was computed under "
                f"autocast ({(m.get('inference') or {}).get('amp', '?')}). Rescore with steerlab eval RUN."]
    inf = m["inference"]
    return [m["precision_note"] + ".", m["scoring"]["vs"] + "; explained variance = " + m["scoring"]["explained_variance"] + ".",
            f"Inference, batch {inf['batch']}, {inf['runs']} timed runs after {inf['warmup']} warm-up runs, in {inf['precision']}: "
            f"forward = {inf['forward']['includes']}; end-to-end = {inf['end_to_end']['includes']}."]


def run_tables(m: dict[str, Any], label: str | None = None) -> dict[str, Any]:
    """Tables 2 and 3 of one metrics.json as headers + rows, with the notes saying what they hold (for the UI)."""
    label = label or m["arch"]
    return {"table2": {"headers": T2, "rows": table2_rows(m, label)}, "table3": {"headers": T3, "rows": table3_rows(m, label)},
            "notes": scoring_notes(m), "ablation_notes": {space: b.get("note", "") for space, b in M.ablation_blocks(m).items()},
            "scoring_version": M.scoring_version(m)}


BESIDE_TABLES = (F.ABLATION, F.PER_LEVEL, F.CLOSED_LOOP_RATES)
"""Figures a report draws under the table they plot, not among the others."""


def _figure(figs: list[F.Fig], name: str, heading: str = "h3") -> str:
    """The figure called ``name`` inlined (empty if there is none)."""
    return figure_html([f for f in figs if f.name == name], heading=heading)


def render(d: dict[str, Any], figs: list[F.Fig]) -> str:
    cfg, m, s = d["config"], d["metrics"], d["summary"]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>steerlab run {escape(d['run'])}</title><style>{CSS}</style></head><body>",
             f"<h1>Run <code>{escape(d['run'])}</code>: {escape(str(cfg.get('model', '?')))}</h1>"]
    parts.append(_table(["setting", "value"], [[k, json.dumps(v) if isinstance(v, (dict, list)) else v] for k, v in cfg.items()]))
    if s:
        parts.append(_table(["training", "value"], [[k, json.dumps(v) if isinstance(v, dict) else v] for k, v in s.items()]))
    if m:
        t = run_tables(m)
        parts.append("<h2>Test metrics (paper Table 2)</h2>" + "".join(f"<p class='muted'>{escape(n)}</p>" for n in t["notes"])
                     + _table(t["table2"]["headers"], t["table2"]["rows"]))
        parts.append("<h2>Ablation (paper Table 3)</h2>" + "".join(f"<p class='muted'>{escape(space)}: {escape(note)}</p>"
                                                                     for space, note in t["ablation_notes"].items())
                     + _table(t["table3"]["headers"], t["table3"]["rows"]) + _figure(figs, F.ABLATION))
        if "quantized_accuracy" in m["modes"]["both"]:
            parts.append(f"<p>Quantized accuracy (prediction rounded to the nearest level): {m['modes']['both']['quantized_accuracy']:.3f}</p>")
        rows = [[f"{r['level']:+.1f}", r["n"], r["mae"], r["rmse"], r["bias"], r["accuracy"]] for r in m.get("per_level", [])]
        parts.append("<h2>Error per steering level</h2>" + _table(["level (rad/s)", "n", "MAE (rad/s)", "RMSE (rad/s)", "bias (rad/s)",
                                                                   "quantized acc."], rows) + _figure(figs, F.PER_LEVEL))
        if m.get("test_gates"):
            parts.append(f"<p>Mean gates on the test set: w_rgb {m['test_gates']['w_rgb']:.3f}, w_depth {m['test_gates']['w_depth']:.3f}</p>")
    else:
        parts.append("<p class='muted'>Not evaluated yet: run <code>steerlab eval RUN</code>.</p>")
    parts.append(figure_html([f for f in figs if f.name not in BESIDE_TABLES and not f.name.startswith(F.SCORED_ON)]))
    parts.append(_scored_on_section(d.get("scored_on") or [], figs))
    cl = d.get("closedloop")
    if cl and cl.get("aggregate", {}).get("collisions_per_100m_ci"):
        a, ex = cl["aggregate"], cl.get("expert") or {}

        def ci(v: dict[str, float] | None) -> str:
            return "n/a" if not v else f"{v['value']:.2f} [{v['lo']:.2f}, {v['hi']:.2f}]"

        suite = (cl.get("suite") or {}).get("tag", "custom")
        parts.append(f"<h2>Closed loop (suite {escape(suite)})</h2>" + _table(
            ["figure (95% CI)", "this run", "expert"],
            [["distance driven (m)", f"{a['driving_distance_m']:.1f}", f"{ex.get('driving_distance_m', 0):.1f}" if ex else "n/a"],
             ["collisions per 100 m", ci(a["collisions_per_100m_ci"]), ci(ex.get("collisions_per_100m_ci"))],
             ["interventions per 100 m", ci(a["interventions_per_100m_ci"]), ci(ex.get("interventions_per_100m_ci"))],
             ["collision-free share", ci(a["collision_free_share_ci"]), ci(ex.get("collision_free_share_ci"))]])
            + _figure(figs, F.CLOSED_LOOP_RATES))
    if d["card"]:
        c = d["card"]
        parts.append("<h2>Export</h2>" + _table(["file", "value"], [["onnx", "export/model.onnx"], ["torchscript", "export/model.ts"],
                                                                    ["parity (ONNX max |diff|)", c["parity"]["onnx_max_abs_diff"]]]))
    parts.append("</body></html>")
    return "".join(parts)


def _scored_on_section(scored: list[dict[str, Any]], figs: list[F.Fig]) -> str:
    """The run scored on other datasets: a table (errors x10^3 rad/s, like Table 2) and each
    dataset's confusion matrix; empty when it was scored on none."""
    if not scored:
        return ""
    rows = []
    for s in scored:
        ds, sc = s["dataset"], s["scores"]
        rows.append([f"{ds.get('id')}" + (f" ({ds['name']})" if ds.get("name") else ""), ds.get("frames"), ds.get("label") or "",
                     f"{1e3 * sc['mae']:.2f}", f"{1e3 * sc['rmse']:.2f}", f"{1e3 * sc['medae']:.2f}", f"{sc['vs_r2']:.3f}",
                     f"{100 * sc['quantized_accuracy']:.1f} %" if "quantized_accuracy" in sc else "",
                     "yes" if s.get("same_dataset") else "no"])
    head = ("<h2>Scored on other datasets</h2><p class='muted'>Frames the run was not tested on "
            "(<code>steerlab eval RUN --on DATASET</code>), fp32, normalized as the run was trained; "
            "errors x10^3 rad/s.</p>")
    table = _table(["dataset", "frames", "labels", "MAE", "RMSE", "MedAE", "VS (R²)", "on the right level", "its own dataset"], rows)
    return head + table + figure_html([f for f in figs if f.name.startswith(F.SCORED_ON)])


def write_report(run_dir: str | Path) -> Path:
    """Write ``report.html`` (self-contained) and ``plots/*.{svg,pdf,png}``; return the HTML path."""
    run_dir = Path(run_dir)
    d = collect(run_dir)
    figs = F.run_figures(d)
    write_figures(figs, run_dir / "plots")  # also removes figures the run no longer has (the step curve once epochs exist)
    out = run_dir / "report.html"
    out.write_text(render(d, figs), encoding="utf-8")
    return out


COMPARE_LAYOUT = 2
"""Bumped when a comparison gains or changes a figure or table, so older ones are drawn again
(2: the ablation figure)."""


def inputs_key(run_dirs: list[Path]) -> str:
    """A digest of what a comparison is drawn from: each run folder's files and export card, by
    name, size and modification time, and the comparison's layout."""
    h = hashlib.sha256(f"layout {COMPARE_LAYOUT};".encode())
    for r in run_dirs:
        for p in sorted([*Path(r).glob("*"), Path(r) / "export" / "model_card.json"]):
            if p.is_file():
                st = p.stat()
                h.update(f"{p}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _cached(out_dir: Path, name: str, key: str, formats: tuple[str, ...]) -> dict[str, Any] | None:
    """The comparison already written for ``key`` in at least ``formats``, if all its files are still there."""
    try:
        res: dict[str, Any] = json.loads((out_dir / f"{name}.json").read_text())
    except (OSError, ValueError):
        return None
    files = [Path(res.get("html", "")), Path(res.get("markdown", "")),
             *(Path(res.get("figures_dir", "")) / f for fig in res.get("figures", []) for f in fig.get("files", []))]
    fresh = res.get("inputs_key") == key and set(formats) <= set(res.get("formats", ()))
    return res if fresh and all(f.is_file() for f in files) else None


def compare(run_dirs: list[Path], out_dir: Path, name: str = "compare", formats: tuple[str, ...] = F.FORMATS) -> dict[str, Any]:
    """Tables 2 and 3 for several runs side by side, plus the overlaid figures in ``formats``;
    writes html/json/csv/md/figures. A comparison whose runs have not changed since it was last
    written for the same formats is read back instead of drawn again (drawing takes seconds)."""
    key = inputs_key(run_dirs)
    if (done := _cached(out_dir, name, key, formats)) is not None:
        done.pop("inputs_key")
        done.pop("formats")
        return done
    data = [collect(r) for r in run_dirs]
    t2, t3, notes = [], [], {}
    for d in data:
        if d["metrics"]:
            t2 += table2_rows(d["metrics"], F.run_label(d))
            t3 += table3_rows(d["metrics"], F.run_label(d))
            notes[d["run"]] = scoring_notes(d["metrics"])
    figs = F.compare_figures(data)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / f"{name}-figures"
    write_figures(figs, fig_dir, formats)
    result = {"runs": [d["run"] for d in data], "table2": {"headers": T2, "rows": t2}, "table3": {"headers": T3, "rows": t3},
              "notes": notes, "figures": json.loads((fig_dir / "figures.json").read_text()), "figures_dir": str(fig_dir)}
    html = [f"<!doctype html><html><head><meta charset='utf-8'><title>steerlab comparison</title><style>{CSS}</style></head><body>",
            "<h1>Run comparison</h1><h2>Test metrics (Table 2)</h2>", _table(T2, t2), "<h2>Ablation (Table 3)</h2>", _table(T3, t3),
            _figure(figs, F.ABLATION), "".join(f"<p class='muted'>{escape(run)}: {escape(' '.join(n))}</p>" for run, n in notes.items()),
            figure_html([f for f in figs if f.name not in BESIDE_TABLES]), "</body></html>"]
    (out_dir / f"{name}.html").write_text("".join(html), encoding="utf-8")
    paper = P.side_by_side_markdown([(F.run_label(d), d["metrics"]) for d in data if d["metrics"]])
    (out_dir / f"{name}.md").write_text(paper, encoding="utf-8")
    with open(out_dir / f"{name}.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["table", *T2])
        for r in t2:
            w.writerow(["2", *r])
        w.writerow(["table", *T3])
        for r in t3:
            w.writerow(["3", *r])
    result["html"] = str(out_dir / f"{name}.html")
    result["markdown"] = str(out_dir / f"{name}.md")
    (out_dir / f"{name}.json").write_text(json.dumps({**result, "inputs_key": key, "formats": list(formats)}, indent=2))  # last: it marks the write complete
    return result
