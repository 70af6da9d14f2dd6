"""A table as data (`Table`: title, header, rows, rules, notes) and its Markdown and LaTeX.

Cells are plain text with Markdown `code` spans and a few symbols (±, —, ✓, ≥, ·); `tex` turns
them into LaTeX (\\texttt, $\\pm$, \\checkmark, ...), so one table renders both ways.
"""

from __future__ import annotations

FORMATS = ("markdown", "latex")


class Table:
    """A titled table: header, rows, separators before some rows, and notes under it."""

    def __init__(self, title: str, header: list[str], label: str = ""):
        self.title, self.header, self.label = title, header, label
        self.rows: list[list[str]] = []
        self.rules: set[int] = set()  # row indices preceded by a separator
        self.notes: list[str] = []

    def add(self, cells: list[str]) -> None:
        if len(cells) != len(self.header):
            raise ValueError(f"{self.title!r}: a row of {len(cells)} cells under a header of "
                             f"{len(self.header)} ({cells} vs {self.header})")
        self.rows.append([str(c) for c in cells])

    def rule(self) -> None:
        """A separator before the next row (none at the top)."""
        if self.rows:
            self.rules.add(len(self.rows))

    def markdown(self) -> str:
        def cell(s: str) -> str:
            return s.replace("|", "\\|") if s else " "

        lines = [f"**{self.title}**", ""]
        lines.append("| " + " | ".join(cell(h) for h in self.header) + " |")
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in self.rows]
        if self.notes:
            lines.append("")
            lines += [f"- {n}" for n in self.notes]
        return "\n".join(lines)

    def latex(self) -> str:
        cols = "l" + "c" * (len(self.header) - 1)
        lines = ["\\begin{table}[htbp]", "\\centering", "\\footnotesize",
                 f"\\caption{{{tex(self.title)}}}"]
        if self.label:
            lines.append(f"\\label{{{self.label}}}")
        lines += ["\\resizebox{\\textwidth}{!}{%", f"\\begin{{tabular}}{{{cols}}}", "\\toprule",
                  " & ".join(tex(h) for h in self.header) + " \\\\", "\\midrule"]
        for i, row in enumerate(self.rows):
            if i in self.rules:
                lines.append("\\midrule")
            lines.append(" & ".join(tex(c) for c in row) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}}"]
        if self.notes:
            lines.append("\\par\\smallskip\\raggedright")
            lines += [f"{tex(n)}\\par" for n in self.notes]
        lines.append("\\end{table}")
        return "\n".join(lines)


_TEX_ESCAPES = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "$": "\\$", "#": "\\#",
                "_": "\\_", "{": "\\{", "}": "\\}", "~": "\\textasciitilde{}",
                "^": "\\textasciicircum{}", "±": "$\\pm$", "—": "--", "✓": "\\checkmark",
                "≥": "$\\geq$", "·": "$\\cdot$"}


def tex(s: str) -> str:
    """LaTeX for a cell: special characters escaped, `code` spans in \\texttt."""
    parts = str(s).split("`")
    if len(parts) % 2 == 0:  # an unpaired backtick is literal
        parts = [str(s).replace("`", "'")]
    out = []
    for i, part in enumerate(parts):
        esc = "".join(_TEX_ESCAPES.get(ch, ch) for ch in part)
        out.append(f"\\texttt{{{esc}}}" if i % 2 else esc)
    return "".join(out)


def render(tables: list[Table], fmt: str) -> str:
    """The tables in `fmt` ('markdown' or 'latex'), a blank line apart."""
    if fmt == "latex":
        return "\n\n".join(t.latex() for t in tables)
    return "\n\n".join(t.markdown() for t in tables)
