"""The report of `alva reproduce`: this run's Tables 2, 3, 4 and A2 beside the paper's (evaluation/paper.py).

Written to the report folder (default OUT/report): `report.md`, `figures/` (the training curves:
mean ± std per evaluator, and every run on its own), `eval/` (the full evaluation report of the
sweep, with its figures) and `summary.json` (every number of the tables).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from evaluation import paper
from evaluation.reproduce import (
    BASELINES,
    SMOKE_LINE,
    SMOKE_NOTE,
    SMOKE_TRAIN,
    run_name,
)
from evaluation.runner import ABLATION_LABELS, ABLATIONS, RunConfig, now


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _pm(mean, std) -> str:
    return "—" if mean is None else f"{mean:.1f} ± {std:.1f}"


def _rel(path: Path) -> str:
    """A path as the reader should see it: relative to the working directory when inside it."""
    try:
        return (
            os.path.relpath(Path(path).resolve(), Path.cwd())
            if Path(path).resolve().is_relative_to(Path.cwd())
            else str(path)
        )
    except ValueError:
        return str(path)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_each_run(runs, path: Path) -> None:
    """Every training run's curve on its own line: one panel per workspace, a colour per evaluator."""
    from trainer.report import _order

    plt = _plt()
    workspaces = _order({r.workspace for r in runs})
    evaluators = sorted({r.evaluator for r in runs})
    colours = {e: f"C{i}" for i, e in enumerate(evaluators)}
    fig, axes = plt.subplots(1, len(workspaces), figsize=(4.2 * len(workspaces), 3.4), squeeze=False)
    for ax, ws in zip(axes[0], workspaces, strict=True):
        for r in sorted((r for r in runs if r.workspace == ws), key=lambda r: (r.evaluator, r.seed)):
            x, y = r.series()
            if len(x):
                ax.plot(x, 100 * y, color=colours[r.evaluator], marker=".", alpha=0.8, label=f"{r.evaluator} s{r.seed}")
        ax.set_title(ws)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("task completion (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- the sections -----------------------------------------------------------------------------


def table2_section(repro, evaluators: list[str], figdir: Path, summary: dict) -> list[str]:
    from trainer.report import _order, find_runs, plot_curves, summarise

    plan, folder = repro.plan, repro.folder
    dirs = [
        repro.out / "train" / run_name(*r) for r in plan.train_runs(evaluators) if folder.done("train-" + run_name(*r))
    ]
    lines = []
    if not dirs:
        return ["No training run has finished yet.", ""]
    runs = find_runs(dirs)
    table = summarise(runs)
    workspaces = _order({ws for _, ws in table})
    order = [e for e in ("oracle", "clip", "r3m", "roboclip", "alva") if any(ev == e for ev, _ in table)]
    rows = []
    for ev in order:
        cells = [table.get((ev, ws)) for ws in workspaces]
        shown = [_pm(100 * c["mean"], 100 * c["std"]) + f" (n={c['n']})" if c else "—" for c in cells]
        got = [c for c in cells if c]
        avg = _pm(100 * np.mean([c["mean"] for c in got]), 100 * np.mean([c["std"] for c in got])) if got else "—"
        rows.append([ev] + shown + [avg])
        summary.setdefault("table2", {})[ev] = {
            ws: {k: c[k] for k in ("mean", "std", "n")} for ws, c in zip(workspaces, cells, strict=True) if c
        }
    lines += [
        "**This run**: maximum task-completion rate (%) over the evaluation points of each run, mean ± std over "
        "seeds (n = seeds); *average*: the mean of the workspaces' means ± the mean of their stds, as the paper's "
        "Average column.",
        "",
        _table(["evaluator"] + workspaces + ["average"], rows),
        "",
    ]
    prow = [
        [ev] + [_pm(*paper.TABLE2[ev][w]) for w in paper.TABLE2_WORKSPACES] + [_pm(*paper.TABLE2[ev]["Average"])]
        for ev in ("oracle", "clip", "r3m", "roboclip", "alva")
    ]
    lines += [
        f"**The paper** ({paper.TABLE2_SOURCE}; its workspaces are ALFRED floor plans, not these BabyAI ones, so "
        "only the averages and the ordering of the evaluators compare):",
        "",
        _table(["evaluator"] + list(paper.TABLE2_WORKSPACES) + ["average"], prow),
        "",
    ]
    side = []
    for ev in ("oracle", "clip", "r3m", "roboclip", "alva"):
        mine = next((r[-1] for r in rows if r[0] == ev), "not run")
        side.append([ev, mine, _pm(*paper.TABLE2[ev]["Average"])])
    lines += ["Side by side (average over workspaces, %):", "", _table(["evaluator", "this run", "paper"], side), ""]
    plot_curves(runs, figdir / "training_curves.png")
    plot_each_run(runs, figdir / "training_runs.png")
    lines += [
        "![learning curves: mean ± std over seeds](figures/training_curves.png)",
        "",
        "![every training run](figures/training_runs.png)",
        "",
    ]
    detail = []
    for _key, c in sorted(table.items()):
        for r in c["runs"]:
            last = r["last"]
            marker = folder.done("train-" + Path(r["path"]).name) or {}
            detail.append(
                [
                    f"`{Path(r['path']).name}`",
                    f"{100 * r['best']:.0f}",
                    r["at_env_steps"],
                    f"{100 * r['final']:.0f}",
                    last.get("env_steps", ""),
                    last.get("updates", ""),
                    last.get("stored", ""),
                    last.get("invalid", ""),
                    last.get("failed", ""),
                    marker.get("wall_s", ""),
                ]
            )
    lines += [
        "Runs:",
        "",
        _table(
            [
                "run",
                "max (%)",
                "at env steps",
                "final (%)",
                "env steps",
                "updates",
                "stored rewards",
                "invalid",
                "failed",
                "wall (s)",
            ],
            detail,
        ),
        "",
    ]
    return lines


def _side_by_side(
    rows_mine: dict[str, dict], rows_paper: dict[str, dict], labels: dict[str, str], first: str = "configuration"
) -> str:
    header = [first]
    for k in ("Acc.", "Prec.", "Rec.", "F1"):
        header += [f"{k} this run", f"{k} paper"]
    rows = []
    for key, label in labels.items():
        mine, theirs = rows_mine.get(key), rows_paper.get(key)
        row = [label]
        for k in ("accuracy", "precision", "recall", "f1"):
            cell = (mine or {}).get(k)
            if cell is None or cell["mean"] is None:
                row.append("—")
            else:
                text = _pm(100 * cell["mean"], 100 * cell["std"])
                row.append(text if cell["n"] == cell["of"] else f"{text} ({cell['n']}/{cell['of']} ws)")
            row.append(_pm(*theirs[k]) if theirs else "—")
        rows.append(row)
    return _table(header, rows)


def eval_sections(repro, summary: dict, banner: list[str]) -> tuple[list[str], list[str], list[str], list[str]]:
    """Tables 3, 4, A2 and the segment-length section; the full evaluation report goes to eval/."""
    from evaluation.report import build_report, compute, load_runs, pick_base

    sweep = repro.out / "sweep"
    none = ["No evaluation run yet.", ""]
    if not sweep.is_dir() or not any((c / "run.json").is_file() for c in sweep.iterdir()):
        return none, none, none, none
    runs = [r for r in load_runs([sweep]) if r.records]
    if not runs:
        return none, none, none, none
    build_report(
        [Path(_rel(sweep))],
        repro.report_dir / "eval",
        base=RunConfig(repro.plan.base_length).name,
        title="Evaluation sweep of the reproduce run",
        notes=banner,
    )
    metrics = compute(runs)
    base = pick_base(runs, RunConfig(repro.plan.base_length).name)
    size = sum(1 for line in (repro.out / "data" / "index.jsonl").read_text().splitlines() if line.strip())
    partial = [f"`{r.name}` ({len(r.records)} of {size})" for r in runs if len(r.records) < size]
    note = [f"Runs still incomplete: {', '.join(partial)}.", ""] if partial else []
    # Table 3
    mine3 = {
        r.config.ablation: metrics[r.name]["evaluative"]["across_workspaces"]
        for r in runs
        if r.config.segment_length == base.config.segment_length
    }
    t3 = note + [
        f"Evaluative scoring at F = {base.config.segment_length}: each metric per workspace, then mean ± std "
        "(population) over the workspaces, as the paper's Table 3 (F1 averaged over workspaces). The paper: "
        f"{paper.TABLE3_SOURCE}.",
        "",
        _side_by_side(mine3, paper.TABLE3, {k: ABLATION_LABELS[k] for k in ABLATIONS}),
        "",
    ]
    pooled = [
        [ABLATION_LABELS[r.config.ablation]]
        + [
            "—"
            if metrics[r.name]["evaluative"]["overall"][k] is None
            else f"{100 * metrics[r.name]['evaluative']['overall'][k]:.1f}"
            for k in ("accuracy", "precision", "recall", "f1")
        ]
        for r in runs
        if r.config.segment_length == base.config.segment_length
    ]
    t3 += [
        "Pooled (one confusion matrix over all trajectories of all workspaces):",
        "",
        _table(["configuration", "Acc. (%)", "Prec. (%)", "Rec. (%)", "F1 (%)"], pooled),
        "",
        "![ablations](eval/figures/ablations.png)"
        if (repro.report_dir / "eval/figures/ablations.png").exists()
        else "",
        "",
    ]
    summary["table3"] = mine3
    # Table 4
    bm = metrics[base.name]
    if "preference_classification" in bm:
        pc = bm["preference_classification"]
        mine4 = {"preference": pc["across_workspaces"], "evaluative": bm["evaluative"]["across_workspaces"]}
        pref = bm["preference"]
        t4 = [
            f"`{base.name}`, the fully integrated input. Evaluative: predicted success ⇔ score 3. Preference-based: "
            "predicted success ⇔ the trajectory was preferred in every valid comparison it took part in (pairs of one "
            "instruction drawn without the labels, "
            f"{pc['comparisons_per_trajectory'] or 0:.1f} comparisons per trajectory; "
            "definition in docs/evaluation.md). "
            f"Mean ± std over workspaces. The paper: {paper.TABLE4_SOURCE}.",
            "",
            _side_by_side(
                mine4, paper.TABLE4, {"preference": "preference-based", "evaluative": "evaluative"}, "feedback type"
            ),
            "",
            f"Pooled: preference-based accuracy {_pc(pc['overall']['accuracy'])}, "
            f"precision {_pc(pc['overall']['precision'])}, "
            f"recall {_pc(pc['overall']['recall'])}, F1 {_pc(pc['overall']['f1'])}; evaluative accuracy "
            f"{_pc(bm['evaluative']['overall']['accuracy'])}, F1 {_pc(bm['evaluative']['overall']['f1'])}.",
            "",
            f"Extra (not in the paper): pairwise accuracy on the {pref['pairs']} pairs of different progress: "
            f"preference {_pc(pref['accuracy'])}, "
            f"the evaluative scores on the same pairs {_pc(bm['implied_preference']['accuracy'])} "
            "(ties count as wrong).",
            "",
        ]
        summary["table4"] = mine4
    else:
        t4 = note + ["The preference mode of the base run has not run yet.", ""]
    # Table A2
    rows = []
    for backbone, t in bm["stage_latency"].items():
        rows.append(
            [
                f"`{backbone}` (this run, `{base.name}`)",
                t["n"],
                f"{t['stage1_s']:.3f}",
                f"{t['stage2_s']:.3f}",
                f"{t['total_s']:.3f}",
                "—" if t["stage1_share"] is None else f"{100 * t['stage1_share']:.1f}",
            ]
        )
    for name, t in paper.TABLE_A2.items():
        rows.append(
            [
                f"{name} (paper)",
                "—",
                f"{t['stage1_s']:.1f}",
                f"{t['stage2_s']:.1f}",
                f"{t['total_s']:.1f}",
                f"{t['stage1_share']:.1f}",
            ]
        )
    ta2 = [
        "Per backbone: Stage 1 per trajectory (the sum of its segment calls, as if queried one after another), the "
        "Stage-2 call, their total and Stage 1's share; means over the trajectories with no cached answer, from the "
        f"`latency_s` of each result. The paper: {paper.TABLE_A2_SOURCE}.",
        "",
        _table(["VLM", "trajectories", "Stage 1 (s)", "Stage 2 (s)", "Total (s)", "Stage 1 share (%)"], rows),
        "",
    ]
    summary["table_a2"] = bm["stage_latency"]
    # Segment length
    length_runs = [r for r in runs if r.config.ablation == base.config.ablation]
    rows = [
        [r.config.segment_length]
        + [
            _pm(
                100 * metrics[r.name]["evaluative"]["across_workspaces"][k]["mean"],
                100 * metrics[r.name]["evaluative"]["across_workspaces"][k]["std"],
            )
            if metrics[r.name]["evaluative"]["across_workspaces"][k]["mean"] is not None
            else "—"
            for k in ("accuracy", "precision", "recall", "f1")
        ]
        for r in length_runs
    ]
    seg = [
        "The paper's Figure 4 (no numbers printed: it finds F = 20 best offline and uses F = 10 in the closed loop). "
        "Mean ± std over workspaces:",
        "",
        _table(["F", "Acc. (%)", "Prec. (%)", "Rec. (%)", "F1 (%)"], rows),
        "",
    ]
    if (repro.report_dir / "eval/figures/segment_length.png").exists():
        seg += ["![segment length](eval/figures/segment_length.png)", ""]
    seg += [
        "Every configuration in full (confusion matrices, invalid shares, latencies): "
        "[eval/report.md](eval/report.md).",
        "",
    ]
    return t3, t4, ta2, seg


def _pc(x) -> str:
    return "—" if x is None else f"{100 * x:.1f}%"


def data_section(repro) -> list[str]:
    from evaluation.dataset import DatasetError, load_dataset, summarize

    try:
        ds = load_dataset(repro.out / "data")
    except (DatasetError, OSError):
        return ["Not collected yet.", ""]
    table = summarize(ds)
    rows, total = [], np.zeros(3, int)
    for ws, c in sorted(table.items()):
        row = np.array([c["success"], c["partial"], c["failure"]])
        total += row
        ret = np.mean([e["subtasks_done"] / e["num_subtasks"] for e in ds if e["workspace"] == ws])
        rows.append([ws, *row, int(row.sum()), f"{ret:.2f}"])
    ret = np.mean([e["subtasks_done"] / e["num_subtasks"] for e in ds])
    rows.append(["**all**", *total, int(total.sum()), f"{ret:.2f}"])
    lines = [
        (
            "From the policies of the oracle runs at every evaluation point (`alva eval collect --from-checkpoints`), "
            "the natural mix of outcomes"
            if not repro.plan.balanced
            else "The balanced set of graded controllers (`--balanced`)"
        )
        + f". The paper: about {paper.DATA_PER_ENVIRONMENT} per environment, from controllers at "
        "different training stages. *Return*: the mean fraction of sub-tasks done.",
        "",
        _table(["workspace", "success", "partial", "failure", "trajectories", "return"], rows),
        "",
    ]
    stages = ds.info.get("stages")
    if stages:
        rows = []
        for ws, v in sorted(stages.items()):
            by_run: dict[str, list[str]] = {}
            for st in v:  # a snapshot lives in RUN/snapshots/ (or is RUN/checkpoint.pt)
                f = Path(st["file"])
                run = (f.parent.parent if f.parent.name == "snapshots" else f.parent).name
                by_run.setdefault(run, []).append(str(st["env_steps"]))
            rows.append([ws, len(v), "; ".join(f"`{run}`: {', '.join(steps)}" for run, steps in by_run.items())])
        lines += [
            "Training stages (the env steps of each policy snapshot used, per run):",
            "",
            _table(["workspace", "policies", "env steps"], rows),
            "",
        ]
    return lines


def progress_section(repro, evaluators: list[str]) -> list[str]:
    plan, folder = repro.plan, repro.folder
    rows = []
    oracle = plan.train_runs(["oracle"]) if "oracle" in evaluators else []
    others = plan.train_runs([e for e in evaluators if e != "oracle"])
    count = lambda runs: sum(bool(folder.done("train-" + run_name(*r))) for r in runs)  # noqa: E731
    rows.append(["1. train-oracle", f"{count(oracle)} / {len(oracle)} runs"])
    c = folder.done("collect")
    rows.append(["2. collect", f"{c['trajectories']} trajectories" if c else "to do"])
    s = folder.done("sweep")
    rows.append(["3. sweep", f"{len(s['runs'])} configurations + preference" if s else "to do (or incomplete)"])
    rows.append(
        ["4. train", f"{count(others)} / {len(others)} runs ({', '.join(e for e in evaluators if e != 'oracle')})"]
    )
    lines = [_table(["step", "state"], rows), ""]
    failures = folder.failures()
    if failures:
        lines += [
            "Failed (a rerun tries again): "
            + ", ".join(f"`{k}` (exit {v.get('returncode')})" for k, v in failures.items()),
            "",
        ]
    lines += ["- " + n for n in repro.notes] + ([""] if repro.notes else [])
    return lines


def write_report(repro, evaluators: list[str]) -> Path:
    plan = repro.plan
    out = repro.report_dir
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    steps = SMOKE_TRAIN[SMOKE_TRAIN.index("--steps") + 1]
    banner = [SMOKE_NOTE.format(steps=steps)] if plan.smoke else []
    summary: dict = {"plan": plan.__dict__, "written_at": now()}
    wall = _wall(repro)
    lines = ["# ALVA: reproduction of the paper's protocol" + (" (smoke run, simulated VLM)" if plan.smoke else ""), ""]
    lines += banner + ([""] if banner else [])
    lines += [
        f"Written {summary['written_at']}. Workspaces: {', '.join(plan.workspaces)}; "
        f"seeds {', '.join(map(str, plan.seeds))}; "
        f"training preset `{plan.preset}`; evaluators run: {', '.join(evaluators)}. Wall time: this invocation "
        f"{wall['this_s']:.0f} s, all invocations {wall['total_s']:.0f} s.",
        "",
    ]

    def section(title: str, body: list[str]) -> None:
        lines.extend([f"## {title}", ""] + ([f"> **{SMOKE_LINE}**", ""] if banner else []) + body)

    section("Progress", progress_section(repro, evaluators))
    section("Data set", data_section(repro))
    section(
        "Table 2: closed-loop training, maximum task completion", table2_section(repro, evaluators, figdir, summary)
    )
    t3, t4, ta2, seg = eval_sections(repro, summary, banner)
    section("Table 3: ablations of the inputs", t3)
    section("Table 4: evaluative against preference-based feedback", t4)
    section("Table A2: per-stage latency", ta2)
    section("Segment length (the paper's Figure 4)", seg)
    skipped = [e for e in BASELINES if e in plan.evaluators and e not in evaluators]
    body = [
        'What differs from the paper, and why, is listed in `docs/evaluation.md` ("Deviations from the paper") and '
        "`docs/trainer.md`."
    ]
    if skipped:
        body += ["", f"Not run here: {', '.join(skipped)} (see Progress)."]
    section("Deviations", body + [""])
    section(
        "Reproduce",
        [
            "```bash",
            repro.command or "alva reproduce ...",
            "```",
            "",
            f"Run folder: `{_rel(repro.out)}` (resumable: rerun the same command).",
            "",
        ],
    )
    (out / "report.md").write_text("\n".join(lines))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return out / "report.md"


def _wall(repro) -> dict:
    """This invocation's wall time, and the sum over invocations (kept in OUT/wall.json)."""
    path = repro.out / "wall.json"
    this = time.monotonic() - repro.started
    seen = json.loads(path.read_text()) if path.exists() else {"invocations": []}
    runs = [r for r in seen["invocations"] if r.get("started") != getattr(repro, "started_at", None)]
    runs.append({"started": getattr(repro, "started_at", None), "wall_s": round(this, 1)})
    path.write_text(json.dumps({"invocations": runs}, indent=2) + "\n")
    return {"this_s": this, "total_s": sum(r["wall_s"] for r in runs)}
