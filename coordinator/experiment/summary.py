"""An experiment's results: summary.md, summary.csv and box plots, the seed's numbers beside ours.

Reads ``DIR/plan.json`` and ``DIR/trials/*/*.json`` only, so it runs on a
finished, a running or an interrupted experiment alike; the tables say how
many trials of each cell are in.
"""
from __future__ import annotations

import csv
import io
import json
import tomllib
from pathlib import Path

import numpy as np

from common.atomic import atomic_write_bytes

from coordinator.experiment.spec import format_value

SEED_TABLES = Path(__file__).with_name("seed_tables.toml")
# measure -> (heading, scale to the tables' unit)
MEASURES = {"accuracy": ("gesture accuracy (%)", 100.0), "under_threshold": ("frames under the threshold (%)", 100.0),
            "rms_keypoint": ("RMS keypoint error (world units)", 1.0),
            "frames_per_second": ("frames/s", 1.0)}


def seed_tables() -> dict:
    with open(SEED_TABLES, "rb") as f:
        return tomllib.load(f)


def seed_value(table: str, settings: dict) -> tuple[float, float, int] | None:
    """The seed's (median, mean, row) for a cell's settings, or None where the table has no such cell."""
    tables = seed_tables()
    if table == "4.2":
        t = tables["table_4_2"]
        if settings.get("model") != t["model"] or settings.get("repeat") not in t["repeat"]:
            return None
        j = t["repeat"].index(settings["repeat"])
        for r in t["rows"]:
            if r["k"] == settings.get("k") and r["particles"] == settings.get("particles"):
                return r["median"][j], r["mean"][j], r["row"]
        return None
    if table == "4.3":
        t = tables["table_4_3"]
        model = settings.get("model")
        if model not in ("constrained", "motion"):
            return None
        column = f"{model}_{settings.get('gamma_rule', 'fixed')}"
        for r in t["rows"]:
            if sorted(r["cameras"]) == sorted(settings.get("cameras", [])):
                return r[column][0], r[column][1], r["row"]
        return None
    raise ValueError(f"seed table {table!r}: expected 4.2 or 4.3")


def seed_figure_names() -> list[str]:
    """The figures whose statements seed_tables.toml holds ("4.9", ...)."""
    return [k[len("figure_"):].replace("_", ".") for k in seed_tables() if k.startswith("figure_")]


def _matches(settings: dict, where: dict) -> bool:
    return all(settings.get(k) == v for k, v in where.items())


def _label(cell: dict, leave_out) -> str:
    return ", ".join(f"{a}={format_value(v)}" for a, v in cell["axes"].items() if a not in leave_out) or "all"


def statement_value(st: dict, rows: list[dict], measure: str) -> tuple[float | None, str]:
    """Our number for one of the seed's statements on a figure (seed_tables.toml, "kind"), and its
    details; (None, why) where this experiment has no cell the statement speaks of."""
    def med(r):
        return r[measure]["median"]

    done = [r for r in rows if r[measure]["n"]]
    if st["kind"] == "drop":
        of, against = st["of"], st["against"]
        n_cams = {"min_cameras": lambda n: n >= st["min_cameras"], "max_cameras": lambda n: n <= st["max_cameras"]}
        by_settings = {json.dumps(r["cell"]["settings"], sort_keys=True): r for r in done}
        pairs = []
        for r in done:
            s = r["cell"]["settings"]
            if not _matches(s, of) or not all(f(len(s["cameras"])) for k, f in n_cams.items() if k in st):
                continue
            twin = by_settings.get(json.dumps({**s, **against}, sort_keys=True))
            if twin is not None:
                pairs.append((_label(r["cell"], set(of) | set(against)), med(twin) - med(r)))
        if not pairs:
            return None, "no such pair of cells here"
        mean = float(np.mean([d for _, d in pairs]))
        return mean, "; ".join(f"{lab}: {d:+.1f}" for lab, d in pairs) + (f" (mean {mean:+.1f})" if len(pairs) > 1 else "")
    cells = [r for r in done if _matches(r["cell"]["settings"], st.get("where", {}))]
    if not cells:
        return None, "no such cell here"
    if st["kind"] == "max":
        best = max(cells, key=med)
        return med(best), f"{med(best):.1f} ({_label(best['cell'], ())})"
    if st["kind"] == "min_trial":
        scale = MEASURES[measure][1]
        low = min(((t[measure] * scale, t["trial"], r) for r in cells for t in r["trials"] if t.get(measure) is not None),
                  key=lambda x: x[0])
        return low[0], f"{low[0]:.1f} ({_label(low[2]['cell'], ())}, trial {low[1]})"
    if st["kind"] == "argmax":
        per, over = st["per"], st["over"]
        groups: dict = {}
        for r in cells:
            groups.setdefault(r["cell"]["settings"][per], []).append(r)
        if not any(len(g) > 1 for g in groups.values()):
            return None, f"no {per} with several {over} here"
        parts = [f"{per}={k}: {over}={max(g, key=med)['cell']['settings'][over]}" for k, g in sorted(groups.items())]
        return None, "; ".join(parts)
    raise ValueError(f"seed statement kind {st['kind']!r}: expected drop, max, min_trial or argmax")


def load_trials(out: Path) -> dict[str, list[dict]]:
    """Every finished trial, by cell id."""
    by_cell: dict[str, list[dict]] = {}
    for p in sorted((out / "trials").glob("*/*.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        by_cell.setdefault(r.get("cell", p.parent.name), []).append(r)
    return by_cell


def stats(values: list) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if not v.size:
        return {"n": 0, "median": None, "mean": None, "q1": None, "q3": None, "min": None, "max": None}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"n": int(v.size), "median": float(med), "mean": float(v.mean()), "q1": float(q1), "q3": float(q3),
            "min": float(v.min()), "max": float(v.max())}


def _fmt(x, digits=1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def plan_grids(plan: dict) -> list[dict]:
    """The plan's grids: its named ones, or its one grid (name None) over every cell."""
    return plan.get("grids") or [{"name": None, "title": None, "axes": list(plan["axes"])}]


def run_title(plan: dict) -> str:
    """The spec's title, marked "(--quick)" for a run of its [quick] reduction: not the full experiment."""
    return plan["title"] + (" (--quick)" if plan.get("quick") else "")


def grid_rows(rows: list[dict], grid: dict) -> list[dict]:
    if grid["name"] is None:
        return rows
    return [r for r in rows if grid["name"] in r["cell"].get("grids", [])]


def summarize(out: str | Path) -> dict:
    """Write DIR/summary.md, DIR/summary.csv and DIR/boxplot-AXIS.png; returns what was written."""
    out = Path(out)
    plan_path = out / "plan.json"
    if not plan_path.exists():
        raise FileNotFoundError(f"{plan_path}: no experiment here (run `phalanx experiment SPEC --out {out}` first)")
    plan = json.loads(plan_path.read_text())
    trials = load_trials(out)
    axes = [a for a in plan["axes"]]
    measure = plan["measure"]
    table = plan.get("seed_table")
    measures = [measure] + [m for m in MEASURES if m != measure]
    rows = []
    for cell in plan["cells"]:
        got = sorted(trials.get(cell["id"], []), key=lambda r: r["trial"])
        row = {"cell": cell, "trials": got}
        for m in measures:
            scale = MEASURES[m][1]
            row[m] = stats([None if r.get(m) is None else r[m] * scale for r in got])
        row["seed"] = seed_value(table, cell["settings"]) if table else None
        rows.append(row)

    # --- csv ---
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    grids = plan_grids(plan)
    named = grids[0]["name"] is not None
    head = ["cell", *axes, "take", *(["grids"] if named else []), "trials", "expected"]
    for m in measures:
        head += [f"{m}_{s}" for s in ("median", "mean", "q1", "q3", "min", "max")]
    if table:
        head += ["seed_table", "seed_row", "seed_median", "seed_mean"]
    w.writerow(head)
    for row in rows:
        c = row["cell"]
        line = [c["id"], *[format_value(c["axes"].get(a)) for a in axes], c["settings"]["take"],
                *([";".join(c.get("grids", []))] if named else []),
                row[measure]["n"] if row["trials"] else 0, plan["trials"]]
        for m in measures:
            line += ["" if row[m][s] is None else f"{row[m][s]:.4f}" for s in ("median", "mean", "q1", "q3", "min", "max")]
        if table:
            sv = row["seed"]
            line += [table, *(["", "", ""] if sv is None else [sv[2], sv[0], sv[1]])]
        w.writerow(line)
    atomic_write_bytes(out / "summary.csv", buf.getvalue().encode())

    # --- plots ---
    plots = []  # (grid, path)
    for g in grids:
        g_rows = grid_rows(rows, g)
        for a in g["axes"]:
            if len({format_value(r["cell"]["axes"].get(a)) for r in g_rows}) > 1:
                p = out / (f"boxplot-{a}.png" if g["name"] is None else f"boxplot-{g['name']}-{a}.png")
                boxplot(g_rows, g["axes"], a, measure, p, plan, g["title"] or g["name"])
                plots.append((g["name"], p))

    # --- markdown ---
    name, _ = MEASURES[measure]
    n_done = sum(len(r["trials"]) for r in rows)
    n_all = len(rows) * plan["trials"]
    md = [f"# {run_title(plan)}", "",
          f"- spec: `{plan['spec']}`" + (" (--quick)" if plan.get("quick") else ""),
          f"- {len(rows)} cells x {plan['trials']} trials: {n_done} of {n_all} trials finished",
          f"- trial t of every cell runs with seed {plan['seed']} + t; headline: {name}", ""]
    commits = sorted({str(r.get("commit")) for row in rows for r in row["trials"]})
    devices = sorted({str(r.get("device")) for row in rows for r in row["trials"]})
    if commits:
        md += [f"- commit: {', '.join(commits)}; device: {', '.join(devices)}", ""]
    for g in grids:
        g_axes = axes if g["name"] is None else g["axes"]
        hdr = [*g_axes, "trials", "median/mean", "quartiles"]
        if table:
            hdr += [f"seed Table {table} median/mean (row)"]
        hdr += ["frames/s (median)"]
        heading = name if g["name"] is None else f"{g['title'] or g['name']}: {name}"
        md += [f"## {heading}", "", "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for row in grid_rows(rows, g):
            c, s = row["cell"], row[measure]
            line = [format_value(c["axes"].get(a)) for a in g_axes]
            line += [f"{s['n']}/{plan['trials']}", f"{_fmt(s['median'])}/{_fmt(s['mean'], 2)}",
                     f"{_fmt(s['q1'])}-{_fmt(s['q3'])}"]
            if table:
                sv = row["seed"]
                line += ["—" if sv is None else f"{sv[0]:.1f}/{sv[1]:.2f} ({sv[2]})"]
            line += [_fmt(row["frames_per_second"]["median"], 2)]
            md.append("| " + " | ".join(line) + " |")
        md.append("")
        md += [f"![{p.stem}]({p.name})" + "\n" for gname, p in plots if named and gname == g["name"]]
    if table:
        src = seed_tables()[f"table_{table.replace('.', '_')}"]["source"]
        md += [f"Seed: {src} (coordinator/experiment/seed_tables.toml; row: the table's row).", ""]
    others = [m for m in measures if any(row[m]["n"] for row in rows)]
    hdr = [*axes, *(MEASURES[m][0] for m in others)]
    md += ["## Every measure, median/mean", "", "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for row in rows:
        line = [format_value(row["cell"]["axes"].get(a)) for a in axes]
        line += [f"{_fmt(row[m]['median'], 2)}/{_fmt(row[m]['mean'], 2)}" for m in others]
        md.append("| " + " | ".join(line) + " |")
    md.append("")
    for fig in plan.get("seed_figures", []):
        t = seed_tables()[f"figure_{fig.replace('.', '_')}"]
        if t["measure"] != measure:
            continue
        md += [f"## What the seed's text says of Figure {fig}", "",
               f"{t['source']}; the figure is a box plot whose values the text does not give. Ours: "
               f"medians of {name} (the lowest single trial where the seed speaks of one); a drop is the "
               f"median of the cell compared with less that of the cell the statement speaks of, pair by pair "
               f"(positive: worse).", "",
               "| row | the seed | the seed's number | ours |", "|---|---|---|---|"]
        for st in t["statements"]:
            _, ours = statement_value(st, rows, measure)
            seed_number = "—" if st.get("value") is None else f"{st['value']:g}"
            md.append(f"| {st['row']} | \"{st['quote']}\" — {st['says']} | {seed_number} | {ours} |")
        md += ["", f"(coordinator/experiment/seed_tables.toml, [figure_{fig.replace('.', '_')}]; row: the "
                   f"statement's place in the text.)", ""]
    if not named:
        for _, p in plots:
            md += [f"![{p.stem}]({p.name})", ""]
    atomic_write_bytes(out / "summary.md", "\n".join(md).encode())
    return {"summary.md": out / "summary.md", "summary.csv": out / "summary.csv", "plots": [p for _, p in plots],
            "trials": n_done, "expected": n_all}


def boxplot(rows: list[dict], axes: list[str], axis: str, measure: str, path: Path, plan: dict,
            grid_title: str | None = None) -> None:
    """One box per cell, grouped by ``axis``'s value, in the style of the seed's Figure 4.2:
    the median (red), the quartiles (the box), whiskers to the furthest trial within 1.5 IQR of
    the box, and the trials beyond as outliers (+)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the other axes that vary label the boxes
    others = [a for a in axes if a != axis and len({format_value(r["cell"]["axes"].get(a)) for r in rows}) > 1]
    values = []
    for r in rows:
        v = format_value(r["cell"]["axes"].get(axis))
        if v not in values:
            values.append(v)
    data, labels, positions, centres = [], [], [], []
    x = 1.0
    for v in values:
        group = [r for r in rows if format_value(r["cell"]["axes"].get(axis)) == v]
        start = x
        for r in group:
            scale = MEASURES[measure][1]
            data.append([t[measure] * scale for t in r["trials"] if t.get(measure) is not None] or [np.nan])
            labels.append("\n".join(f"{a}={format_value(r['cell']['axes'].get(a))}" for a in others) or v)
            positions.append(x)
            x += 1.0
        centres.append(((start + x - 1.0) / 2, v))
        x += 0.8
    width = max(6.0, 0.45 * len(data) + 2.0)
    fig, ax = plt.subplots(figsize=(min(width, 60.0), 4.4), dpi=100)
    ax.boxplot(data, positions=positions, widths=0.6, whis=1.5, sym="+",
               medianprops={"color": "red"}, boxprops={"color": "blue"}, whiskerprops={"color": "blue", "ls": "--"},
               capprops={"color": "black"}, flierprops={"markeredgecolor": "red", "marker": "+"})
    ax.set_xticks(positions)
    ax.set_xticklabels(labels, fontsize=7, rotation=90 if len(others) > 1 else 0)
    ax.set_ylabel(MEASURES[measure][0])
    top = ax.get_ylim()[1]
    for cx, v in centres:
        ax.text(cx, top, f"{axis}={v}", ha="center", va="bottom", fontsize=8)
    where = f"{run_title(plan)}, {grid_title}" if grid_title else run_title(plan)
    ax.set_title(f"{where}: by {axis}", pad=16, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
