"""Refresh the README's measured figures and pictures from a finished demo run.

    .venv/bin/python scripts/update_readme.py [runs/demo]

Replaces the block between ``<!-- demo-figures:begin -->`` and ``<!-- demo-figures:end -->``
with the table built from the run's own ``fit/metrics.json``, ``dataset/render_info.json``
and ``viewer/view.json``, and copies the run's figures to ``docs/``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from invrender.report import metrics_table  # noqa: E402

BEGIN, END = "<!-- demo-figures:begin -->", "<!-- demo-figures:end -->"


def main() -> int:
    run = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "runs" / "demo"
    load = lambda p: json.loads(p.read_text()) if p.is_file() else {}  # noqa: E731
    metrics = load(run / "fit" / "metrics.json")
    if not metrics:
        print(f"no finished demo in {run}: run `make demo` first", file=sys.stderr)
        return 2
    table = metrics_table(metrics, load(run / "dataset" / "render_info.json"),
                          load(run / "viewer" / "view.json"))
    extra = (f"\n\nTrain frames {metrics['train_frames']}, held-out frames "
             f"{metrics['test_frames']}, {metrics['shaded_samples_per_step']:,} shaded "
             f"samples per step, {metrics['threads']} threads, shading kernel: "
             f"{metrics.get('compile_plan', '').split(':')[0] or 'eager'}. Height RMSE in "
             f"world units: "
             f"{metrics['height_rmse_world']:.3g} (height_scale {metrics['height_scale']}).")
    readme = ROOT / "README.md"
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        print("README.md has no figures block", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + BEGIN + "\n" + table + extra + "\n" + END + tail)
    docs = ROOT / "docs"
    docs.mkdir(exist_ok=True)
    for name in ("maps", "viewer", "curve"):
        src = run / "report" / f"{name}.png"
        if src.is_file():
            shutil.copyfile(src, docs / f"demo_{name}.png")
    print(f"README figures refreshed from {run}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
