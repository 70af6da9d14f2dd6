"""Paper-style Tables 1, 4 and 5 from mfp run directories, our numbers beside the paper's.

    python experiments/tables.py DIR [DIR ...] [--format markdown|latex|both] [--stage val|test]
                                 [--out FILE] [--results-md FILE] [--readme FILE]
                                 [--figures DIR] [--paper FILE] [--reference FILE] [--digits N]

Each DIR is a run directory (`logs/<task>/runs/<time>_<name>/`), a multirun directory
(`logs/<task>/multiruns/<time>_<name>/`, one job directory per job) or any folder above them: job
directories are found recursively (a folder holding `metrics.json` or `.hydra/config.yaml`).

- Rows are keyed by `run_name` (conf/experiment/*.yaml sets one per table row; the full model is
  `mfp`), within one block per data setting (source, metric convention, K): runs on different
  data never share a row.
- Our numbers are mean ± sample std (ddof = 1) over the seeds of a row, with the number of runs.
  Two runs of one row with the same seed count once (the latest finished one), so a rerun or a
  resumed job does not weigh double.
- A job that raised (no metrics.json, or one without validation metrics) makes its row say
  "failed (see <job dir>/<task>.log)"; finished seeds of the same row are still aggregated. A
  metric a run did not log is "—".
- Every block states the data it was measured on. The paper's numbers are on real nuScenes /
  Argoverse; numbers on mfp's synthetic scenes are not comparable to them, only the ordering of
  rows within a table is.

The work is done by the `experiments.results` package; this file is its command line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# run as a script, this folder is on sys.path but the repository root (experiments.results) is not
REPO = str(Path(__file__).resolve().parent.parent)
if REPO not in sys.path:
    sys.path.insert(0, REPO)

from experiments.results.aggregate import kept_dirs  # noqa: E402
from experiments.results.collect import collect_runs, display_path  # noqa: E402
from experiments.results.figures import write_figures  # noqa: E402
from experiments.results.paper_tables import PAPER_RESULTS, build_tables, load_paper  # noqa: E402
from experiments.results.readme import (  # noqa: E402
    README_BEGIN,
    README_END,
    readme_markdown,
    results_markdown,
    write_section,
)
from experiments.results.studies import REFERENCE_RESULTS, load_reference  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="run or multirun directories (searched recursively)")
    ap.add_argument("--format", choices=("markdown", "latex", "both"), default="markdown")
    ap.add_argument("--stage", choices=("val", "test"), default="val")
    ap.add_argument("--out", help="write the tables to this file instead of stdout")
    ap.add_argument("--results-md", help="write (or replace) a RESULTS.md section in this file")
    ap.add_argument("--readme", help="write (or replace) the headline section of this README")
    ap.add_argument("--figures", help="write the figures (corruption, learning curves, scenes) "
                                      "into this folder and link them")
    ap.add_argument("--paper", default=str(PAPER_RESULTS), help="the paper's numbers (YAML)")
    ap.add_argument("--reference", default=str(REFERENCE_RESULTS),
                    help="published ETH/UCY numbers and the av1_real peer (YAML)")
    ap.add_argument("--digits", type=int, default=3, help="decimals of our numbers")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        runs = collect_runs(args.dirs)
    except FileNotFoundError as err:
        print(f"tables.py: {err}", file=sys.stderr)
        return 2
    paper = load_paper(args.paper)
    reference = load_reference(args.reference)
    failed = [r for r in runs if r["status"] != "ok"]
    print(f"tables.py: {len(runs)} job directories, {len(failed)} failed", file=sys.stderr)
    kept = kept_dirs(runs)
    for r in failed:
        note = "" if r["dir"] in kept else " [superseded by a finished run of the same seed]"
        print(f"  failed: {display_path(Path(r['dir']))}: {r['reason']}{note}", file=sys.stderr)
    if not runs:
        print("tables.py: no run found; printing the paper's numbers only", file=sys.stderr)
    fmts = ("markdown", "latex") if args.format == "both" else (args.format,)
    parts = []
    for fmt in fmts:
        parts += build_tables(runs, paper, args.stage, fmt, args.digits, reference).values()
    text = "\n\n".join(parts) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    figures = write_figures(runs, args.figures, args.stage) if args.figures else {}
    if args.results_md:
        write_section(args.results_md, results_markdown(
            runs, paper, args.stage, args.dirs, args.digits, reference=reference, figures=figures,
            relative_to=Path(args.results_md).resolve().parent))
    if args.readme:
        write_section(args.readme, readme_markdown(
            runs, args.stage, reference, figures, Path(args.readme).resolve().parent),
            README_BEGIN, README_END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
