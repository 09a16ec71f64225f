"""`alva train report RUN...`: learning curves (PNG) and the table of maximum task-completion rates.

Runs are grouped by (evaluator, workspace); seeds of a group are averaged. The curves are
mean ± std over seeds of the task-completion rate at each evaluation point (one panel per
workspace, one line per evaluator, like the paper's figure); the table gives, per evaluator and
workspace, the mean ± std over seeds of each run's maximum task-completion rate (the paper's
Table 2), and their average over workspaces.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np


@dataclass
class Run:
    path: Path
    evaluator: str
    workspace: str
    seed: int
    rows: list[dict]

    def series(self, metric: str = "success_rate") -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for r in self.rows:
            if r.get(metric) not in (None, ""):
                xs.append(float(r["env_steps"]))
                ys.append(float(r[metric]))
        return np.array(xs), np.array(ys)

    def best(self, metric: str = "success_rate") -> tuple[float, dict]:
        rows = [r for r in self.rows if r.get(metric) not in (None, "")]
        if not rows:
            return float("nan"), {}
        row = max(rows, key=lambda r: float(r[metric]))
        return float(row[metric]), row


def short_ws(workspace: str) -> str:
    return workspace.split("/")[-1].removesuffix("-v0")


def find_runs(paths: Sequence[str | Path]) -> list[Run]:
    """Run folders (holding metrics.csv), given directly or anywhere below the given folders."""
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / "metrics.csv").exists():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(m.parent for m in p.rglob("metrics.csv")))
        else:
            raise FileNotFoundError(f"{p}: not a run folder (no metrics.csv) nor a folder of runs")
    runs = []
    for d in dict.fromkeys(found):
        with (d / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
        cfg = json.loads((d / "config.json").read_text()) if (d / "config.json").exists() else {}
        first = rows[0] if rows else {}
        runs.append(
            Run(
                d,
                cfg.get("evaluator", first.get("evaluator", "?")),
                short_ws(cfg.get("workspace", first.get("workspace", "?"))),
                int(cfg.get("seed", first.get("seed", 0))),
                rows,
            )
        )
    return runs


def _order(workspaces) -> list[str]:
    from .envs import WORKSPACES  # the four first, in their order; any others after

    known = [w for w in WORKSPACES if w in workspaces]
    return known + sorted(w for w in workspaces if w not in WORKSPACES)


def summarise(runs: list[Run], metric: str = "success_rate") -> dict:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[(r.evaluator, r.workspace)].append(r)
    table = {}
    for (ev, ws), rs in groups.items():
        bests = np.array([r.best(metric)[0] for r in rs])
        table[(ev, ws)] = {
            "mean": float(np.nanmean(bests)),
            "std": float(np.nanstd(bests)),
            "n": len(rs),
            "runs": [
                {
                    "path": str(r.path),
                    "seed": r.seed,
                    "best": r.best(metric)[0],
                    "at_env_steps": int(float(r.best(metric)[1].get("env_steps", 0) or 0)),
                    "at_time_s": float(r.best(metric)[1].get("time_s", 0) or 0),
                    "final": float(r.rows[-1][metric]) if r.rows else float("nan"),
                    "last": r.rows[-1] if r.rows else {},
                }
                for r in rs
            ],
        }
    return table


def markdown_table(table: dict, baselines: dict[str, float] | None = None) -> str:
    evaluators = sorted({ev for ev, _ in table})
    workspaces = _order({ws for _, ws in table})
    head = "| evaluator | " + " | ".join(workspaces) + " | average |"
    lines = [head, "|" + "---|" * (len(workspaces) + 2)]
    for ev in evaluators:
        cells, means = [], []
        for ws in workspaces:
            c = table.get((ev, ws))
            if c is None:
                cells.append("–")
                continue
            means.append(c["mean"])
            cells.append(f"{100 * c['mean']:.1f} ± {100 * c['std']:.1f} (n={c['n']})")
        avg = f"{100 * np.mean(means):.1f}" if means else "–"
        lines.append(f"| {ev} | " + " | ".join(cells) + f" | {avg} |")
    if baselines:
        vals = [baselines.get(ws) for ws in workspaces]
        shown = [f"{100 * v:.1f}" if v is not None else "–" for v in vals]
        got = [v for v in vals if v is not None]
        lines.append("| random policy | " + " | ".join(shown) + f" | {100 * np.mean(got):.1f} |" if got else "")
    return "\n".join(lines) + "\n"


def plot_curves(runs: list[Run], out: Path, metric: str = "success_rate") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    workspaces = _order({r.workspace for r in runs})
    evaluators = sorted({r.evaluator for r in runs})
    fig, axes = plt.subplots(1, len(workspaces), figsize=(4.2 * len(workspaces), 3.4), squeeze=False)
    for ax, ws in zip(axes[0], workspaces, strict=True):
        for ev in evaluators:
            rs = [r for r in runs if r.workspace == ws and r.evaluator == ev]
            series = [r.series(metric) for r in rs]
            series = [(x, y) for x, y in series if len(x)]
            if not series:
                continue
            end = min(x[-1] for x, _ in series)
            grid = np.unique(np.concatenate([x[x <= end] for x, _ in series]))
            ys = np.stack([np.interp(grid, x, y) for x, y in series])
            mean, std = ys.mean(0), ys.std(0)
            ax.plot(grid, 100 * mean, label=f"{ev} (n={len(series)})")
            ax.fill_between(grid, 100 * (mean - std), 100 * (mean + std), alpha=0.2)
        ax.set_title(ws)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("task completion (%)")
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def random_baseline(workspace: str, episodes_per_task: int = 20, seed: int = 0) -> float:
    """Task-completion rate of a uniformly random policy on a workspace's fixed tasks."""
    from gymnasium import spaces

    from .envs import BabyAIWorkspaceEnv

    env = BabyAIWorkspaceEnv(workspace, render_rgb=False)
    assert isinstance(env.action_space, spaces.Discrete)  # gymnasium types it as any Space
    rng = np.random.default_rng(seed)
    wins = 0
    for task in range(env.num_tasks):
        for _ in range(episodes_per_task):
            env.reset(options={"task": task})
            term = trunc = False
            while not (term or trunc):
                _, _, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
            wins += bool(info["success"])
    return wins / (env.num_tasks * episodes_per_task)


def write_report(
    paths: Sequence[str | Path],
    out_dir: str | Path,
    metric: str = "success_rate",
    baseline: bool = False,
    title: str = "Training report",
    report_name: str = "report.md",
    preamble: str = "",
) -> dict:
    runs = find_runs(paths)
    if not runs:
        raise FileNotFoundError("no runs found")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = summarise(runs, metric)
    baselines = None
    if baseline:
        from .envs import WORKSPACES

        baselines = {ws: random_baseline(ws) for ws in {ws for _, ws in table} if ws in WORKSPACES}
    png = plot_curves(runs, out / "curves.png", metric)
    md = markdown_table(table, baselines)
    detail = [
        "| run | evaluator | workspace | seed | max | at env steps | at time (s) | final | env steps | "
        "updates | stored | invalid | failed | wall clock (s) |",
        "|" + "---|" * 14,
    ]
    for (ev, ws), c in sorted(table.items()):
        for r in c["runs"]:
            last = r["last"]
            detail.append(
                f"| {Path(r['path']).name} | {ev} | {ws} | {r['seed']} | {100 * r['best']:.0f}% | "
                f"{r['at_env_steps']} | {r['at_time_s']:.0f} | {100 * r['final']:.0f}% | "
                f"{last.get('env_steps', '')} | {last.get('updates', '')} | {last.get('stored', '')} | "
                f"{last.get('invalid', '')} | {last.get('failed', '')} | {last.get('time_s', '')} |"
            )
    (out / "table.md").write_text(md)
    text = (
        f"# {title}\n\n{preamble}Maximum task-completion rate (%) over the evaluation points, mean ± std over "
        f"seeds.\n\n{md}\n![learning curves]({png.name})\n\n## Runs\n\n" + "\n".join(detail) + "\n"
    )
    (out / report_name).write_text(text)
    summary = {f"{ev}/{ws}": {k: v for k, v in c.items() if k != "runs"} for (ev, ws), c in table.items()}
    if baselines:
        summary["random"] = baselines
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return {"png": str(png), "table": md, "report": str(out / report_name), "summary": summary}
