"""Paper-style tables from mfp run directories, split by job.

    collect       crawl run directories, read each job (metrics.json through mfp.record.RunRecord)
    aggregate     blocks per data setting, one run per seed, mean ± sample std, table cells
    names         which run is which row; what each data setting is called
    paper_tables  the paper's Tables 1, 3, 4 and 5, and `build_tables` (every table, rendered)
    studies       breakdowns, ETH/UCY, robustness to corrupted histories, other runs
    render        `Table` and its Markdown / LaTeX
    figures       the robustness plot; learning curves and scenes copied from the runs
    readme        the RESULTS.md and README sections, patched in between their markers

Only the standard library, numpy, PyYAML and `mfp.record` (no torch, so it loads instantly);
matplotlib only when a figure is drawn. `experiments/tables.py` is the command line.
"""

from .collect import Job, collect_runs
from .figures import write_figures
from .paper_tables import build_tables, load_paper
from .readme import readme_markdown, results_markdown, write_section
from .studies import load_reference

__all__ = ["Job", "build_tables", "collect_runs", "load_paper", "load_reference",
           "readme_markdown", "results_markdown", "write_figures", "write_section"]
