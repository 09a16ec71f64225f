"""`alva eval report`: a Markdown report with the paper's tables, PNG figures and metrics.json.

Input: run folders (`alva eval run`) or sweep folders (`alva eval sweep`, holding run folders).
Output folder: `report.md`, `metrics.json`, `figures/*.png`:

- `confusion_<run>.png`: the binarised score's confusion matrix per workspace and overall
- `segment_length.png`: accuracy, precision, recall, F1, FPR and invalid share against F
- `ablations.png`: the same metrics for video only, + timesteps, + actions, both
- `latency_accuracy.png`: queue-to-result latency (p50) against accuracy, one point per run
- `score_by_progress.png`: mean score by ground-truth number of sub-tasks done
- `reliability_<run>.png`: the reliability diagram of `expected_score` (runs with `distribution`)

Beyond the paper (issue 11), sections appear when the runs hold what they need: test–retest
(runs made with `--repeats`), majority-of-k (`--samples`), prompt paraphrases (runs with a
`prompt_variant`), one-stage against two-stage, frame selection (runs with `frame_selection`),
localisation (`--explain`), degradation (runs of data sets collected with `--action-failure` /
`--occlusion`), calibration (`--distribution`).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from evaluation.metrics import (
    calibration_metrics,
    evaluative_metrics,
    image_metrics,
    implied_preference_metrics,
    latency_metrics,
    localisation_metrics,
    majority_metrics,
    preference_classification,
    preference_metrics,
    retest_metrics,
    spread,
    stage_latency_by_backbone,
)
from evaluation.runner import ABLATION_LABELS, ABLATIONS, RunConfig, RunStore

METRIC_NAMES = {
    "accuracy": "accuracy",
    "precision": "precision",
    "recall": "recall",
    "f1": "F1",
    "fpr": "FPR",
    "invalid_share": "invalid",
}


@dataclass
class Run:
    path: Path
    info: dict
    config: RunConfig
    records: list[dict]
    pairs: list[dict] = field(default_factory=list)
    repeats: dict[str, list[dict]] = field(default_factory=dict)  # test–retest: id -> records by repeat
    alias: str | None = None  # the name in the report when another data set's run has the same name

    @property
    def name(self) -> str:
        return self.alias or self.info.get("name") or self.config.name

    @property
    def dataset(self) -> str:
        return self.info.get("dataset_name") or Path(self.info.get("dataset", "?")).name

    @property
    def num_repeats(self) -> int:
        return int(self.info.get("repeats", 1))


def find_runs(paths: list[Path]) -> list[Path]:
    """Run folders among `paths`: each path is a run folder or a folder of run folders."""
    found: list[Path] = []
    for p in paths:
        p = Path(p)
        if (p / "run.json").is_file():
            found.append(p)
            continue
        children = sorted(c for c in p.iterdir() if (c / "run.json").is_file()) if p.is_dir() else []
        if not children:
            raise FileNotFoundError(f"{p}: neither a run folder (run.json) nor a folder of run folders")
        found += children
    return found


def _order(config: RunConfig) -> tuple:
    return (
        not config.is_plain,
        config.segment_length,
        list(ABLATIONS).index(config.ablation),
        config.mode,
        config.prompt_variant or "",
        config.frame_selection,
        config.samples or 0,
        config.distribution,
        config.explain,
    )


def load_runs(paths: list[Path]) -> list[Run]:
    """The runs under `paths`; the first run's data set is the main one, and a run of another
    data set is named `<run>@<data set>` (the degradation section compares them)."""
    runs = []
    for p in find_runs(paths):
        store = RunStore(p)
        info = store.info()
        records = list(store.results().values())
        run = Run(p, info, RunConfig.from_options(info["options"]), records, list(store.pairs().values()))
        if run.num_repeats > 1:
            run.repeats = store.repeat_results()
        runs.append(run)
    if runs:
        main = runs[0].dataset
        for r in runs:
            if r.dataset != main:
                r.alias = f"{r.config.name}@{r.dataset}"
        runs.sort(key=lambda r: (r.dataset != main, r.dataset, _order(r.config)))
    return runs


def pick_base(runs: list[Run], base: str | None) -> Run:
    if base:
        for r in runs:
            if r.name == base:
                return r
        raise ValueError(f"no run named {base!r}; runs: {', '.join(r.name for r in runs)}")
    for r in runs:
        if r.config == RunConfig():
            return r
    both = [r for r in runs if r.config.ablation == "both" and r.config.is_plain]
    return both[0] if both else runs[0]


# --- formatting -------------------------------------------------------------------------------


def f3(x) -> str:
    return "—" if x is None else f"{x:.3f}"


def fs(x) -> str:
    if x is None:
        return "—"
    return f"{x * 1000:.0f} ms" if x < 1 else f"{x:.2f} s"


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def yes(flag: bool) -> str:
    return "yes" if flag else "no"


def pct(x) -> str:
    return "—" if x is None else f"{100 * x:.1f}"


def pm(cell: dict) -> str:
    """A mean ± std over workspaces, in %, as the paper prints it; (n/of) when a workspace had it undefined."""
    if cell["mean"] is None:
        return "—"
    text = f"{100 * cell['mean']:.1f} ± {100 * cell['std']:.1f}"
    return text if cell["n"] == cell["of"] else f"{text} ({cell['n']}/{cell['of']} ws)"


PAPER_METRICS = ("accuracy", "precision", "recall", "f1")
PAPER_HEADER = ["Acc. (%)", "Prec. (%)", "Rec. (%)", "F1 (%)"]


def across_row(m: dict) -> list[str]:
    """accuracy, precision, recall, F1: mean ± std over workspaces (Tables 3 and 4)."""
    return [pm(m["across_workspaces"][k]) for k in PAPER_METRICS]


def pooled_row(m: dict) -> list[str]:
    return [pct(m["overall"][k]) for k in PAPER_METRICS]


def table3(runs: list[Run], metrics: dict, base: Run) -> str:
    """The ablations at the base F, as Table 3: mean ± std over workspaces, then the pooled figures."""
    same_f = [r for r in runs if r.config.segment_length == base.config.segment_length and r.config.is_plain]
    rows = [[ABLATION_LABELS[r.config.ablation]] + across_row(metrics[r.name]["evaluative"]) for r in same_f]
    pooled = [
        [ABLATION_LABELS[r.config.ablation] + " (pooled)"] + pooled_row(metrics[r.name]["evaluative"]) for r in same_f
    ]
    return table(["configuration"] + PAPER_HEADER, rows + pooled)


def table4(base: Run, metrics: dict) -> str | None:
    """Evaluative against preference feedback, as Table 4 (per-trajectory success classification)."""
    m = metrics[base.name]
    if "preference_classification" not in m:
        return None
    p, e = m["preference_classification"], m["evaluative"]
    rows = [
        ["preference-based"] + across_row(p),
        ["evaluative"] + across_row(e),
        ["preference-based (pooled)"] + pooled_row(p),
        ["evaluative (pooled)"] + pooled_row(e),
    ]
    return table(["feedback type"] + PAPER_HEADER, rows)


def table_a2(runs: list[Run], metrics: dict) -> str:
    """Table A2: per backbone and run, Stage 1 per trajectory, Stage 2, total, Stage 1's share."""
    rows = []
    for r in runs:
        for backbone, t in metrics[r.name]["stage_latency"].items():
            rows.append(
                [
                    f"`{backbone}`",
                    f"`{r.name}`",
                    t["n"],
                    f"{t['stage1_s']:.3f}",
                    f"{t['stage2_s']:.3f}",
                    f"{t['total_s']:.3f}",
                    pct(t["stage1_share"]),
                ]
            )
    return table(["VLM", "run", "trajectories", "Stage 1 (s)", "Stage 2 (s)", "Total (s)", "Stage 1 share (%)"], rows)


# --- figures ----------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_confusion(run: Run, metrics: dict, path: Path) -> None:
    plt = _plt()
    groups = list(metrics["per_workspace"].items()) + [("overall", metrics["overall"])]
    fig, axes = plt.subplots(1, len(groups), figsize=(2.6 * len(groups), 2.9), squeeze=False)
    for ax, (name, m) in zip(axes[0], groups, strict=True):
        c = m["confusion"]
        grid = [[c["tp"], c["fn"]], [c["fp"], c["tn"]]]
        ax.imshow(grid, cmap="Blues", vmin=0, vmax=max(1, max(map(max, grid))))
        for i in range(2):
            for j in range(2):
                ax.text(
                    j,
                    i,
                    str(grid[i][j]),
                    ha="center",
                    va="center",
                    fontsize=12,
                    color="white" if grid[i][j] > 0.6 * max(1, max(map(max, grid))) else "black",
                )
        ax.set_xticks([0, 1], ["score 3", "score < 3"])
        ax.set_yticks([0, 1], ["success", "not success"])
        ax.set_title(f"{name}\nacc {f3(m['accuracy'])}, n={m['n_scored']}", fontsize=9)
        ax.tick_params(labelsize=8)
    axes[0][0].set_ylabel("ground truth")
    fig.suptitle(f"Binarised score vs ground truth ({run.config.label})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _metric_lines(ax, xs, series: dict[str, list]) -> None:
    for key, label in METRIC_NAMES.items():
        ys = [v if v is not None else float("nan") for v in series[key]]
        ax.plot(xs, ys, marker="o", label=label)
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=3)


def fig_segment_length(runs: list[Run], metrics: dict, path: Path) -> None:
    plt = _plt()
    xs = [r.config.segment_length for r in runs]
    series = {k: [metrics[r.name]["evaluative"]["overall"][k] for r in runs] for k in METRIC_NAMES}
    fig, ax = plt.subplots(figsize=(6, 3.6))
    _metric_lines(ax, xs, series)
    ax.set_xticks(xs)
    ax.set_xlabel("segment length F (frames)")
    ax.set_title(f"Metrics against segment length ({ABLATION_LABELS[runs[0].config.ablation]})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_ablations(runs: list[Run], metrics: dict, path: Path) -> None:
    plt = _plt()
    import numpy as np

    keys = list(METRIC_NAMES)
    width = 0.8 / len(runs)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for i, r in enumerate(runs):
        m = metrics[r.name]["evaluative"]["overall"]
        ax.bar(
            np.arange(len(keys)) + i * width, [m[k] or 0 for k in keys], width, label=ABLATION_LABELS[r.config.ablation]
        )
    ax.set_xticks(np.arange(len(keys)) + width * (len(runs) - 1) / 2, [METRIC_NAMES[k] for k in keys])
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(f"Ablations at F = {runs[0].config.segment_length}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_latency_accuracy(runs: list[Run], metrics: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    markers = "osD^vP*X"
    for i, r in enumerate(runs):
        m = metrics[r.name]
        x, y = m["latency"]["end_to_end"]["p50"], m["evaluative"]["overall"]["accuracy"]
        if x is None or y is None:
            continue
        ax.scatter([x], [y], s=45, marker=markers[i % len(markers)], label=r.name)
    if ax.get_legend_handles_labels()[0]:  # no run with both figures: no points, so no legend
        ax.legend(fontsize=8, loc="lower right", ncol=2)
    ax.set_xlabel("queue-to-result latency per trajectory, p50 (s)")
    ax.set_ylabel("accuracy (binarised)")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.set_title("Latency against accuracy, one point per configuration", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_score_by_progress(runs: list[Run], metrics: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for r in runs:
        by = metrics[r.name]["evaluative"]["overall"]["mean_score_by_subtasks"]
        ks = sorted(int(k) for k in by)
        ax.plot(ks, [by[k]["mean"] for k in ks], marker="o", label=r.name)
    ks = sorted({int(k) for r in runs for k in metrics[r.name]["evaluative"]["overall"]["mean_score_by_subtasks"]})
    ax.set_xticks(ks)
    ax.set_xlabel("ground-truth sub-tasks done")
    ax.set_ylabel("mean score")
    ax.set_ylim(-0.1, 3.1)
    ax.set_yticks([0, 1, 2, 3])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Mean score by ground-truth progress", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- the report -------------------------------------------------------------------------------


def compute(runs: list[Run]) -> dict:
    out = {}
    for r in runs:
        by_id = {x["id"]: x for x in r.records}
        entry: dict[str, Any] = {
            "name": r.name,
            "label": r.config.label,
            "options": r.config.options(),
            "evaluative": evaluative_metrics(r.records),
            "latency": latency_metrics(r.records),
            "stage_latency": stage_latency_by_backbone(r.records),
        }
        if r.pairs:
            entry["preference"] = preference_metrics(r.pairs)
            entry["preference_classification"] = preference_classification(r.pairs)
            entry["implied_preference"] = implied_preference_metrics(r.pairs, by_id)
        entry["dataset"] = r.dataset
        entry["dataset_params"] = r.info.get("dataset_params")
        if r.repeats:
            entry["retest"] = retest_metrics(r.repeats)
        extras = {
            "majority": majority_metrics(r.records),
            "localisation": localisation_metrics(r.records, r.config.segment_length),
            "calibration": calibration_metrics(r.records),
            "images": image_metrics(r.records),
        }
        entry.update({k: v for k, v in extras.items() if v is not None})
        out[r.name] = entry
    return out


def _provenance(runs: list[Run]) -> list[str]:
    models: Counter[str] = Counter()
    versions: Counter[str] = Counter()
    for r in runs:
        for x in r.records:
            body = x.get("result") or {}
            if body.get("model"):
                models[f"{body.get('provider')} / {body.get('model')}"] += 1
            if body.get("prompt_version"):
                versions[body["prompt_version"]] += 1
    return [
        "VLM (provider / model): " + (", ".join(f"`{m}` ({n} assessments)" for m, n in models.items()) or "—"),
        "prompt version: " + (", ".join(f"`{v}` ({n})" for v, n in versions.items()) or "—"),
    ]


def _dataset_table(base: Run) -> str:
    counts: dict[str, Counter] = {}
    controllers: Counter = Counter()
    for x in base.records:
        label = x["label"]
        o = "success" if label["success"] else ("partial" if label["subtasks_done"] else "failure")
        counts.setdefault(label["workspace"], Counter())[o] += 1
        controllers[label.get("controller", "—")] += 1
    rows = [[ws, c["success"], c["partial"], c["failure"], sum(c.values())] for ws, c in sorted(counts.items())]
    total: Counter[str] = Counter()
    for c in counts.values():
        total.update(c)
    rows.append(["**all**", total["success"], total["partial"], total["failure"], sum(total.values())])
    text = table(["workspace", "success", "partial (some sub-tasks)", "failure (none)", "trajectories"], rows)
    text += "\n\nControllers: " + ", ".join(f"`{k}` ({v})" for k, v in sorted(controllers.items())) + "."
    return text


def _reliability_rows(runs: list[Run], metrics: dict) -> list[list]:
    rows = []
    for r in runs:
        m = metrics[r.name]["evaluative"]["overall"]
        rows.append(
            [
                f"`{r.name}`",
                r.config.segment_length,
                yes(r.config.use_timesteps),
                yes(r.config.use_actions),
                m["n"],
                m["n_scored"],
                f3(m["accuracy"]),
                f3(m["precision"]),
                f3(m["recall"]),
                f3(m["f1"]),
                f3(m["fpr"]),
                f3(m["invalid_share"]),
                m["n_failed"] + m["n_rejected"],
            ]
        )
    return rows


RELIABILITY_HEADER = [
    "run",
    "F",
    "timesteps",
    "actions",
    "n",
    "scored",
    "accuracy",
    "precision",
    "recall",
    "F1",
    "FPR",
    "invalid share",
    "failed",
]


def _section_header(runs: list[Run], base: Run, title: str, notes: list[str]) -> list[str]:
    lines = [f"# {title}", ""]
    lines += notes + ([""] if notes else [])
    lines += [
        f"Data set: `{base.info.get('dataset_name')}`, {len(base.records)} trajectories. "
        f"Runs: {', '.join(f'`{r.name}`' for r in runs)}. Base configuration: `{base.name}` ({base.config.label}).",
        "",
    ]
    lines += ["- " + p for p in _provenance(runs)] + [""]
    lines += [
        "Score binarised as in the paper: predicted success ⇔ score = 3; ground truth: every sub-task done. "
        "Invalid answers are never turned into a 0: they are counted in *invalid share* "
        "(invalid / answered) and left out of the confusion matrix; *failed* counts infrastructure "
        "errors and refusals, left out of everything else (definitions: `docs/evaluation.md`).",
        "",
    ]
    lines += ["## Data set", "", _dataset_table(base), ""]
    return lines


def _section_reliability(runs: list[Run], metrics: dict, base: Run, figures: dict[str, str]) -> list[str]:
    lines = ["## Reliability by configuration", "", table(RELIABILITY_HEADER, _reliability_rows(runs, metrics)), ""]
    ablation_runs = [r for r in runs if r.config.segment_length == base.config.segment_length and r.config.is_plain]
    if len(ablation_runs) > 1:
        lines += [f"### Ablations (F = {base.config.segment_length})", ""]
        rows: list[list] = []
        for r in ablation_runs:
            m = metrics[r.name]["evaluative"]["overall"]
            rows.append(
                [
                    ABLATION_LABELS[r.config.ablation],
                    f3(m["accuracy"]),
                    f3(m["precision"]),
                    f3(m["recall"]),
                    f3(m["f1"]),
                    f3(m["fpr"]),
                    f3(m["invalid_share"]),
                ]
            )
        lines += [
            "Pooled (one confusion matrix over every trajectory):",
            "",
            table(["configuration", "accuracy", "precision", "recall", "F1", "FPR", "invalid share"], rows),
            "",
            "As the paper's Table 3: each metric per workspace, then mean ± std (population) over the workspaces; "
            "a workspace where a metric is undefined is left out of its mean (noted as n/of ws):",
            "",
            table3(runs, metrics, base),
            "",
        ]
        if "ablations" in figures:
            lines += [f"![ablations]({figures['ablations']})", ""]
    length_runs = [r for r in runs if r.config.ablation == base.config.ablation and r.config.is_plain]
    if len(length_runs) > 1:
        lines += [f"### Segment length ({ABLATION_LABELS[base.config.ablation]})", ""]
        rows = []
        for r in length_runs:
            m, lat = metrics[r.name]["evaluative"]["overall"], metrics[r.name]["latency"]
            rows.append(
                [
                    r.config.segment_length,
                    f"{lat['segments_per_trajectory']:.2f}" if lat["segments_per_trajectory"] else "—",
                    f3(m["accuracy"]),
                    f3(m["f1"]),
                    f3(m["fpr"]),
                    f3(m["invalid_share"]),
                    fs(lat["end_to_end"]["p50"]),
                ]
            )
        lines += [
            table(
                ["F", "segments / trajectory", "accuracy", "F1", "FPR", "invalid share", "queue-to-result p50"], rows
            ),
            "",
        ]
        if "segment_length" in figures:
            lines += [f"![metrics against segment length]({figures['segment_length']})", ""]
    return lines


def _section_per_workspace(metrics: dict, base: Run, figures: dict[str, str]) -> list[str]:
    bm = metrics[base.name]
    lines = [f"## Per workspace (`{base.name}`)", ""]
    rows = []
    groups = list(bm["evaluative"]["per_workspace"].items()) + [("**pooled**", bm["evaluative"]["overall"])]
    for ws, m in groups:
        c = m["confusion"]
        rows.append(
            [
                ws,
                m["n"],
                c["tp"],
                c["fp"],
                c["fn"],
                c["tn"],
                f3(m["accuracy"]),
                f3(m["precision"]),
                f3(m["recall"]),
                f3(m["f1"]),
                f3(m["fpr"]),
                f3(m["invalid_share"]),
            ]
        )
    across = bm["evaluative"]["across_workspaces"]
    rows.append(
        ["**mean ± std over workspaces**", "—", "—", "—", "—", "—"]
        + [
            f"{across[k]['mean']:.3f} ± {across[k]['std']:.3f}" if across[k]["mean"] is not None else "—"
            for k in ("accuracy", "precision", "recall", "f1", "fpr", "invalid_share")
        ]
    )
    lines += [
        table(
            ["workspace", "n", "TP", "FP", "FN", "TN", "accuracy", "precision", "recall", "F1", "FPR", "invalid share"],
            rows,
        ),
        "",
    ]
    for name, rel in figures.items():
        if name.startswith("confusion_"):
            lines += [f"![confusion matrices]({rel})", ""]
    return lines


def _section_score_by_progress(runs: list[Run], metrics: dict, figures: dict[str, str]) -> list[str]:
    lines = ["## Mean score by ground-truth sub-tasks done", ""]
    ks = sorted({int(k) for r in runs for k in metrics[r.name]["evaluative"]["overall"]["mean_score_by_subtasks"]})
    rows = []
    for r in runs:
        by = metrics[r.name]["evaluative"]["overall"]["mean_score_by_subtasks"]
        rows.append([f"`{r.name}`"] + [f"{by[k]['mean']:.2f} (n={by[k]['n']})" if k in by else "—" for k in ks])
    lines += [table(["run"] + [f"{k} done" for k in ks], rows), ""]
    if "score_by_progress" in figures:
        lines += [f"![mean score by progress]({figures['score_by_progress']})", ""]
    return lines


def _section_preference(runs: list[Run], metrics: dict, base: Run) -> list[str]:
    paired = [r for r in runs if r.pairs]
    lines = ["## Evaluative vs preference-based feedback", ""]
    if not paired:
        return lines + ["No pairwise run (`alva eval run --pairwise` or `alva eval sweep --pairwise`).", ""]
    lines += [
        "Pairs: two trajectories of one instruction with different numbers of sub-tasks done; correct when the "
        "judgement names the one with more done. *Preference*: `POST /compare` (one text-only VLM call per pair "
        "over both trajectories' Stage-1 summaries). *Evaluative*: the same pairs judged by the two trajectories' "
        "scores (the higher wins; equal scores are a tie). Accuracy counts ties and invalid answers as wrong; "
        "*decided* leaves them out.",
        "",
    ]
    rows = []
    for r in paired:
        p, e = metrics[r.name]["preference"], metrics[r.name]["implied_preference"]
        lat = metrics[r.name]["latency"]["stage2_call"]
        rows.append(
            [
                f"evaluative (`{r.name}` scores)",
                e["pairs"],
                e["correct"],
                f3(e["accuracy"]),
                e["ties"],
                e["n_invalid"],
                f3(e["accuracy_decided"]),
                "2 (one per trajectory)",
                fs(lat["p50"]),
            ]
        )
        rows.append(
            [
                f"preference (`{r.name}` summaries)",
                p["pairs"],
                p["correct"],
                f3(p["accuracy"]),
                "—",
                p["n_invalid"],
                f3(p["accuracy_decided"]),
                "1 per pair",
                fs(p["latency_call"]["p50"]),
            ]
        )
    lines += [
        table(
            [
                "paradigm",
                "pairs",
                "correct",
                "accuracy",
                "ties",
                "invalid",
                "accuracy (decided)",
                "judgement calls",
                "judgement call p50",
            ],
            rows,
        ),
        "",
    ]
    t4 = table4(base, metrics)
    if t4:
        pc = metrics[base.name]["preference_classification"]
        lines += [
            f"As the paper's Table 4 (`{base.name}`): success classification per trajectory. Evaluative: score 3 "
            "⇔ predicted success. Preference-based: predicted success ⇔ the trajectory was preferred in every "
            "valid comparison it took part in (pairs drawn without the labels, "
            f"{pc['comparisons_per_trajectory'] or 0:.1f} comparisons per trajectory); mean ± std over workspaces, "
            "then pooled (definition: `docs/evaluation.md`).",
            "",
            t4,
            "",
        ]
    for r in paired:
        p = metrics[r.name]["preference"]
        lines += [
            f"`{r.name}`: agent A was the more advanced one in {f3(p['share_a_better'])} of the pairs and was "
            f"preferred in {f3(p['share_a_preferred'])} of the valid answers (a position bias shows as a gap).",
            "",
        ]
    return lines


def _section_latency(runs: list[Run], metrics: dict, figures: dict[str, str]) -> list[str]:
    lines = [
        "## Latency by stage",
        "",
        "Stage 1: every segment's VLM call; Stage 2: every scoring call; queue-to-result: `created_at` to "
        "`finished_at` of each assessment as the service recorded them (it includes queueing behind other "
        "trajectories of the run, so it depends on the run's concurrency and the number of workers). Answers the "
        "service took from its cache are no VLM calls: they are counted in the last column and left out.",
        "",
    ]
    rows = []
    for r in runs:
        lat = metrics[r.name]["latency"]
        s1, s2, e2e = lat["stage1_call"], lat["stage2_call"], lat["end_to_end"]
        rows.append(
            [
                f"`{r.name}`",
                f"{lat['vlm_calls_per_trajectory']:.2f}" if lat["vlm_calls_per_trajectory"] else "—",
                fs(s1["mean"]),
                fs(s1["p50"]),
                fs(s1["p95"]),
                fs(s2["mean"]),
                fs(s2["p50"]),
                fs(s2["p95"]),
                fs(e2e["mean"]),
                fs(e2e["p50"]),
                fs(e2e["p95"]),
                lat["cached_answers"],
            ]
        )
    for r in runs:
        if not r.pairs:
            continue
        p = metrics[r.name]["preference"]
        rows.append(
            [
                f"`{r.name}` pairwise",
                "1 per pair",
                "—",
                "—",
                "—",
                fs(p["latency_call"]["mean"]),
                fs(p["latency_call"]["p50"]),
                fs(p["latency_call"]["p95"]),
                fs(p["end_to_end"]["mean"]),
                fs(p["end_to_end"]["p50"]),
                fs(p["end_to_end"]["p95"]),
                "—",
            ]
        )
    lines += [
        table(
            [
                "run",
                "VLM calls / trajectory",
                "Stage 1 mean",
                "Stage 1 p50",
                "Stage 1 p95",
                "Stage 2 mean",
                "Stage 2 p50",
                "Stage 2 p95",
                "queue-to-result mean",
                "p50",
                "p95",
                "cached answers",
            ],
            rows,
        ),
        "",
    ]
    lines += [
        "### Per-stage latency (Table A2)",
        "",
        "Stage 1: the sum of a trajectory's segment calls (the paper queried them one after another; the service "
        "runs them in parallel, so its queue-to-result time is shorter); Stage 2: the scoring call; means over the "
        "trajectories with no cached answer.",
        "",
        table_a2(runs, metrics),
        "",
    ]
    if "latency_accuracy" in figures:
        lines += [f"![latency against accuracy]({figures['latency_accuracy']})", ""]
    return lines


def _section_reproduce(runs: list[Run], base: Run, sources: list[str] | None) -> list[str]:
    return [
        "## Reproduce",
        "",
        "This report was rendered from the raw results with:",
        "",
        "```bash",
        "alva eval report "
        + " ".join(sources or [str(r.path) for r in runs])
        + f" --base {base.name} --out REPORT_DIR",
        "```",
        "",
    ]


# --- beyond the paper (issue 11) ----------------------------------------------------------------


def _section_retest(runs: list[Run], metrics: dict) -> list[str]:
    rows = []
    for r in runs:
        m = metrics[r.name].get("retest")
        if not m:
            continue
        acc = [a for a in m["accuracy_per_repeat"] if a is not None]
        rows.append(
            [
                f"`{r.name}`",
                m["trajectories"],
                m["repeats"],
                f3(m["flip_rate"]),
                f3(m["flip_rate_valid"]),
                f3(m["flip_rate_binary"]),
                f3(m["mean_pairwise_agreement"]),
                f3(m["fleiss_kappa"]),
                m["n_incomplete"],
                f"{min(acc):.3f}–{max(acc):.3f}" if acc else "—",
            ]
        )
    if not rows:
        return []
    return [
        "## Test–retest",
        "",
        "Every trajectory assessed R times, independently (`alva eval run --repeats R`: the cache bypassed). "
        "Outcome of a repeat: its score 0–3 or *invalid* (its own category, never a 0). *Flip rate*: share of "
        "trajectories whose outcome is not the same in every repeat; *(valid)*: over the valid scores only; "
        "*binary*: the binarised prediction (score = 3) changes. *Agreement*: mean share of agreeing pairs of "
        "repeats. Fleiss' κ over the five categories. A trajectory with a failed repeat is left out "
        "(*incomplete*). Definitions: `docs/evaluation.md`.",
        "",
        table(
            [
                "run",
                "trajectories",
                "R",
                "flip rate",
                "flip rate (valid)",
                "flip rate (binary)",
                "mean pairwise agreement",
                "Fleiss' κ",
                "incomplete",
                "accuracy per repeat (min–max)",
            ],
            rows,
        ),
        "",
    ]


def _section_majority(runs: list[Run], metrics: dict) -> list[str]:
    rows = []
    for r in runs:
        m = metrics[r.name].get("majority")
        if not m:
            continue
        for name, label in (
            ("majority", "majority of k"),
            ("first_vote", "one sample (votes[0])"),
            ("each_vote", "each vote"),
        ):
            g = m[name]
            rows.append(
                [
                    f"`{r.name}`",
                    m["k"],
                    label,
                    g["n"],
                    g["n_scored"],
                    f3(g["accuracy"]),
                    f3(g["f1"]),
                    f3(g["invalid_share"]),
                ]
            )
        rows.append(
            [f"`{r.name}`", m["k"], "mean agreement (votes = score, ÷ k)", "—", "—", f3(m["mean_agreement"]), "—", "—"]
        )
    if not rows:
        return []
    return [
        "## Majority of k samples against one",
        "",
        "Runs with `samples: k`: the service's score is the most frequent valid vote (ties to the lower score; "
        "invalid only when no vote is valid). *One sample*: votes[0] alone, as a run without `samples` would "
        "have scored; *each vote*: every vote as its own assessment. A null vote is invalid.",
        "",
        table(["run", "k", "scored as", "n", "scored", "accuracy", "F1", "invalid share"], rows),
        "",
    ]


METRIC_KEYS = ("accuracy", "precision", "recall", "f1", "invalid_share", "mean_score")


def _metric_row(m: dict) -> list[str]:
    return [f3(m[k]) for k in METRIC_KEYS]


def _section_paraphrase(runs: list[Run], metrics: dict) -> list[str]:
    groups: dict[RunConfig, list[Run]] = {}
    for r in runs:
        if r.config.prompt_variant is not None:
            groups.setdefault(replace(r.config, prompt_variant=None), []).append(r)
    if not groups:
        return []
    lines = [
        "## Prompt paraphrases",
        "",
        "The same data set and configuration under each paraphrase set of the prompts (`options.prompt_variant`); "
        "the spread is over the variants: max − min and the population std. The run without a variant "
        "(the service's default prompts) is shown for reference, outside the spread. *Cached*: answers the "
        "service took from its cache (the same prompt asked before, e.g. the `paper` variant is the default "
        "wording): run with `--no-cache` for fresh ones.",
        "",
    ]
    header = ["variant", "run", "scored"] + ["accuracy", "precision", "recall", "F1", "invalid share", "mean score"]
    header.append("cached")
    by_name = {r.config: r for r in runs}
    for plain, variants in groups.items():
        rows = []
        if plain in by_name:
            ref = metrics[by_name[plain].name]["evaluative"]["overall"]
            cached = metrics[by_name[plain].name]["latency"]["cached_answers"]
            rows.append(["(default)", f"`{by_name[plain].name}`", ref["n_scored"]] + _metric_row(ref) + [cached])
        ms = [metrics[v.name]["evaluative"]["overall"] for v in variants]
        for v, m in zip(variants, ms, strict=True):
            cached = metrics[v.name]["latency"]["cached_answers"]
            rows.append([f"`{v.config.prompt_variant}`", f"`{v.name}`", m["n_scored"]] + _metric_row(m) + [cached])
        spreads = {k: spread(m[k] for m in ms) for k in METRIC_KEYS}
        rows.append(["**range (max − min)**", "—", "—"] + [f3(spreads[k]["range"]) for k in METRIC_KEYS] + ["—"])
        rows.append(["**std**", "—", "—"] + [f3(spreads[k]["std"]) for k in METRIC_KEYS] + ["—"])
        lines += [f"{plain.label}:", "", table(header, rows), ""]
    return lines


def _calls(lat: dict) -> str:
    return f"{lat['vlm_calls_per_trajectory']:.2f}" if lat["vlm_calls_per_trajectory"] else "—"


def _section_one_stage(runs: list[Run], metrics: dict) -> list[str]:
    by_config = {r.config: r for r in runs}
    rows = []
    for r in runs:
        if r.config.mode != "one-stage":
            continue
        pair = [by_config.get(replace(r.config, mode="two-stage")), r]
        for x in pair:
            if x is None:
                continue
            m, lat = metrics[x.name]["evaluative"]["overall"], metrics[x.name]["latency"]
            rows.append(
                [x.config.mode, f"`{x.name}`", m["n_scored"]]
                + [f3(m[k]) for k in ("accuracy", "precision", "recall", "f1", "fpr", "invalid_share")]
                + [_calls(lat), fs(lat["end_to_end"]["p50"])]
            )
    if not rows:
        return []
    return [
        "## One-stage against two-stage",
        "",
        "The paper's missing baseline on the same data: one VLM call sees the whole trajectory (its segments' "
        "composites, the action log, the instruction) and answers under the same strict rule "
        "(`options.mode: one-stage`), against the two-stage pipeline at the same configuration.",
        "",
        table(
            [
                "mode",
                "run",
                "scored",
                "accuracy",
                "precision",
                "recall",
                "F1",
                "FPR",
                "invalid share",
                "VLM calls / trajectory",
                "queue-to-result p50",
            ],
            rows,
        ),  # fmt: skip
        "",
    ]


def _section_frame_selection(runs: list[Run], metrics: dict) -> list[str]:
    by_config = {r.config: r for r in runs}
    rows = []
    for r in runs:
        if r.config.frame_selection == "all":
            continue
        every = by_config.get(replace(r.config, frame_selection="all"))
        ref = (metrics[every.name].get("images") or {}).get("image_bytes", {}).get("mean") if every else None
        for x in [every, r] if every else [r]:
            m, img = metrics[x.name]["evaluative"]["overall"], metrics[x.name].get("images")
            mean_bytes = img["image_bytes"]["mean"] if img else None
            rows.append(
                [f"`{x.config.frame_selection}`", f"`{x.name}`", m["n_scored"]]
                + [f3(m[k]) for k in ("accuracy", "precision", "recall", "f1", "fpr", "invalid_share")]
                + [
                    f"{mean_bytes / 1024:.1f}" if mean_bytes is not None else "—",
                    f"{mean_bytes / ref:.2f}" if mean_bytes is not None and ref else "—",
                    f"{img['frames_shown']['mean']:.1f} / {img['frames_in_segments']['mean']:.1f}" if img else "—",
                    img["n"] if img else 0,
                ]
            )
    if not rows:
        return []
    shown = [r for r in runs if r.config.frame_selection != "all"]
    models = sorted({f"{x['result'].get('provider')} / {x['result'].get('model')}" for r in shown for x in r.records
                     if (x.get("result") or {}).get("model")})  # fmt: skip
    return [
        "## Frame selection",
        "",
        "The same data set and configuration with every frame in the composites (`frame_selection: all`, the "
        "paper's) and with the frames that show no visible change left out (`changed`). *Image KiB*: the mean "
        "over trajectories of the bytes of its segments' composites, as the service reports them "
        "(`segments[k].image_bytes`: measured on the image it built and sends on a VLM call); *× all*: that "
        "mean over the `all` run's; *frames shown*: the mean per trajectory of the frames the composites show, "
        "over the frames its segments hold; *measured*: the trajectories whose every segment reports these.",
        "",
        f"The image figures are the service's, whatever the VLM; the metrics are the VLM's answers "
        f"(VLM: {', '.join(f'`{m}`' for m in models) or '—'}). A VLM that does not look at the pixels (such as "
        "a simulated one that answers from the labels) moves them by sampling noise only: no model result.",
        "",
        table(
            [
                "frame selection",
                "run",
                "scored",
                "accuracy",
                "precision",
                "recall",
                "F1",
                "FPR",
                "invalid share",
                "image KiB / trajectory",
                "× all",
                "frames shown / held",
                "measured",
            ],
            rows,
        ),  # fmt: skip
        "",
    ]


def _section_localisation(runs: list[Run], metrics: dict) -> list[str]:
    rows = []
    for r in runs:
        m = metrics[r.name].get("localisation")
        if not m:
            continue
        rows.append(
            [
                f"`{r.name}`",
                m["labelled"],
                m["n_unlabelled"],
                f3(m["exact"]),
                f3(m["within_one"]),
                f3(m["chance_exact"]),
                f3(m["chance_within_one"]),
                m["n_none"],
                m["n_invalid"],
                f3(m["exact_answered"]),
                f"{f3(m['none_on_success'])} (of {m['successes']})",
            ]
        )
    if not rows:
        return []
    return [
        "## Localisation: which segment first went wrong",
        "",
        "`options.explain`'s answer against the label of collection: for a trajectory that fails, the segment of "
        "the first action that leaves the expert's plan (the BabyAI bot replanned at every step), under the run's "
        "F. *Exact* and *within one* are over the labelled failures; an answer `none` or an invalid one counts "
        "as wrong; *answered* leaves them out. *Unlabelled*: failures that never left the expert's plan, or where "
        "it could not plan (left out). *Chance*: a uniform guess over the segments, on the same trajectories. "
        "On successes the right answer is `none`.",
        "",
        table(
            [
                "run",
                "labelled failures",
                "unlabelled",
                "exact",
                "within one",
                "chance exact",
                "chance within one",
                "`none` answers",
                "invalid",
                "exact (answered)",
                "`none` on successes",
            ],
            rows,
        ),  # fmt: skip
        "",
    ]


def _degradation_of(params: dict | None) -> tuple[float, float]:
    params = params or {}
    return float(params.get("action_failure") or 0.0), float(params.get("occlusion") or 0.0)


def _section_degradation(runs: list[Run], metrics: dict, base: Run) -> list[str]:
    f = base.config.segment_length
    cells: dict[str, dict[bool, Run]] = {}
    for r in runs:
        if r.config.is_plain and r.config.segment_length == f and r.config.use_timesteps:
            cells.setdefault(r.dataset, {})[r.config.use_actions] = r
    if len(cells) < 2:
        return []
    clean = cells.get(base.dataset, {})

    def acc(run: Run | None):
        return metrics[run.name]["evaluative"]["overall"]["accuracy"] if run else None

    rows = []
    for ds, by_actions in cells.items():
        p_fail, p_occ = _degradation_of(next(iter(by_actions.values())).info.get("dataset_params"))
        row: list = [f"`{ds}`", f"{p_fail:g}", f"{p_occ:g}"]
        for with_actions in (True, False):
            run = by_actions.get(with_actions)
            m = metrics[run.name]["evaluative"]["overall"] if run else None
            a, ref = acc(run), acc(clean.get(with_actions))
            delta = f"{a - ref:+.3f}" if a is not None and ref is not None and ds != base.dataset else "—"
            row += [
                f3(m["accuracy"]) if m else "—",
                delta,
                f3(m["f1"]) if m else "—",
                f3(m["invalid_share"]) if m else "—",
            ]
        rows.append(row)
    return [
        "## Degradation: imperfect execution and occlusion",
        "",
        f"The same configuration (F = {f}, timesteps) with and without action conditioning, on data sets "
        "collected with `--action-failure p` (an action silently does nothing with probability p, while the "
        "log still names it) and `--occlusion p` (a grey rectangle over a random quarter of a frame with "
        f"probability p). Δ: accuracy minus that on the clean data set `{base.dataset}`.",
        "",
        table(
            [
                "data set",
                "action failure p",
                "occlusion p",
                "acc. (actions)",
                "Δ",
                "F1 (actions)",
                "invalid (actions)",
                "acc. (no actions)",
                "Δ",
                "F1 (no actions)",
                "invalid (no actions)",
            ],
            rows,
        ),  # fmt: skip
        "",
    ]


def fig_reliability(run: Run, cal: dict, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.6))
    panels = (
        ("bins", "expected_score / 3", "ground-truth progress (sub-tasks done / all)", cal["ece"]),
        ("bins_success", 'P(score = 3) (distribution["3"])', "share successful", cal["ece_success"]),
    )
    for ax, (key, xlabel, ylabel, ece) in zip(axes, panels, strict=True):
        bins = cal[key]
        ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfect calibration")
        centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
        heights = [b["mean_target"] if b["n"] else 0 for b in bins]
        ax.bar(centres, heights, width=0.9 / len(bins), alpha=0.6, label="mean target per bin")
        xs = [b["mean_predicted"] for b in bins if b["n"]]
        ys = [b["mean_target"] for b in bins if b["n"]]
        ax.plot(xs, ys, marker="o", color="C3", label="(mean prediction, mean target)")
        for c, b in zip(centres, bins, strict=True):
            if b["n"]:
                ax.text(c, 0.02, f"n={b['n']}", ha="center", fontsize=7)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_title(f"ECE {f3(ece)}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle(f"Reliability diagram ({run.name})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _section_calibration(runs: list[Run], metrics: dict, figures: dict[str, str]) -> list[str]:
    lines: list[str] = []
    for r in runs:
        cal = metrics[r.name].get("calibration")
        if not cal:
            continue
        if not lines:
            lines = [
                "## Calibration of expected_score",
                "",
                "Runs with `options.distribution`: the backbone's probabilities of the four digits give "
                "`expected_score` = Σ s·p_s. Prediction expected_score / 3 against the ground-truth progress "
                "sub-tasks done / sub-tasks (0, ½, 1 here), in five equal-width bins; ECE = Σ_b (n_b / N) · "
                "|mean prediction_b − mean target_b|. Also P(score = 3) against success. Results whose provider "
                "returned no log-probabilities are counted as *missing* and left out.",
                "",
            ]
        rows = [
            [f"{b['lo']:.1f}–{b['hi']:.1f}", b["n"], f3(b["mean_predicted"]), f3(b["mean_target"]),
             bs["n"], f3(bs["mean_predicted"]), f3(bs["mean_target"])]
            for b, bs in zip(cal["bins"], cal["bins_success"], strict=True)
        ]  # fmt: skip
        lines += [
            f"`{r.name}`: n = {cal['n']} (missing {cal['n_missing']}), ECE {f3(cal['ece'])}, "
            f"ECE of P(score = 3) against success {f3(cal['ece_success'])}.",
            "",
            table(["bin", "n", "mean expected_score / 3", "mean progress", "n", "mean P(3)", "share successful"], rows),
            "",
        ]
        if f"reliability_{r.name}" in figures:
            lines += [f"![reliability diagram]({figures[f'reliability_{r.name}']})", ""]
    return lines


def render(
    runs: list[Run],
    metrics: dict,
    base: Run,
    figures: dict[str, str],
    title: str,
    notes: list[str],
    sources: list[str] | None = None,
    others: list[Run] | None = None,
) -> str:
    """The report's Markdown, section by section (each `_section_*` returns its lines). `runs` are
    the main data set's; `others` the runs of other data sets (the degradation section)."""
    lines = _section_header(runs, base, title, notes)
    lines += _section_reliability(runs, metrics, base, figures)
    lines += _section_per_workspace(metrics, base, figures)
    lines += _section_score_by_progress(runs, metrics, figures)
    lines += _section_preference(runs, metrics, base)
    lines += _section_retest(runs, metrics)
    lines += _section_majority(runs, metrics)
    lines += _section_paraphrase(runs, metrics)
    lines += _section_one_stage(runs, metrics)
    lines += _section_frame_selection(runs, metrics)
    lines += _section_localisation(runs, metrics)
    lines += _section_degradation(runs + (others or []), metrics, base)
    lines += _section_calibration(runs, metrics, figures)
    lines += _section_latency(runs, metrics, figures)
    lines += _section_reproduce(runs + (others or []), base, sources)
    return "\n".join(lines)


def build_report(
    paths: list[Path],
    out: Path,
    base: str | None = None,
    title: str | None = None,
    notes: list[str] | None = None,
    all_confusions: bool = False,
) -> Path:
    """Write report.md, metrics.json and figures/ to `out`; returns the report's path."""
    runs = load_runs(paths)
    if not runs:
        raise ValueError("no runs to report")
    runs = [r for r in runs if r.records] or runs
    main = runs[0].dataset
    others = [r for r in runs if r.dataset != main]
    runs = [r for r in runs if r.dataset == main]
    base_run = pick_base(runs, base)
    metrics = compute(runs + others)
    out = Path(out)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    figures: dict[str, str] = {}

    def add(name: str, draw, *args) -> None:
        draw(*args, figdir / f"{name}.png")
        figures[name] = f"figures/{name}.png"

    for r in runs if all_confusions else [base_run]:
        add(f"confusion_{r.name}", fig_confusion, r, metrics[r.name]["evaluative"])
    length_runs = [r for r in runs if r.config.ablation == base_run.config.ablation and r.config.is_plain]
    if len({r.config.segment_length for r in length_runs}) > 1:
        add("segment_length", fig_segment_length, length_runs, metrics)
    ablation_runs = [r for r in runs if r.config.segment_length == base_run.config.segment_length and r.config.is_plain]
    if len(ablation_runs) > 1:
        add("ablations", fig_ablations, ablation_runs, metrics)
    add("latency_accuracy", fig_latency_accuracy, runs, metrics)
    add("score_by_progress", fig_score_by_progress, runs, metrics)
    for r in runs:
        if metrics[r.name].get("calibration", {}).get("n"):
            add(f"reliability_{r.name}", fig_reliability, r, metrics[r.name]["calibration"])

    text = render(
        runs,
        metrics,
        base_run,
        figures,
        title or "ALVA reliability report",
        notes or [],
        [str(p) for p in paths],
        others,
    )
    (out / "report.md").write_text(text)
    (out / "metrics.json").write_text(
        json.dumps({"base": base_run.name, "runs": metrics}, indent=2, default=str) + "\n"
    )
    return out / "report.md"
