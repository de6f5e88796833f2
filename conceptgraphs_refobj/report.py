"""Human-readable summary of a RefineReport (rich table, plain text when piped)."""

from __future__ import annotations

from .stage import RefineReport


def _where(d) -> str:
    """A decision's object as a person reads it: `obj 17`, or `obj 17+21` for a group of pieces."""
    return "obj " + ("+".join(str(m) for m in d.members) if d.members else str(d.object_index))


def summary_rows(report: RefineReport, refs) -> list[dict]:
    rows = []
    for ref in refs:
        decs = [d for d in report.decisions if d.ref.id == ref.id]
        placed = [d for d in decs if d.accepted]
        best = max(decs, key=lambda d: (d.accepted, d.fitness or -1.0), default=None)
        parts = []
        if placed:
            parts.append("placed on " + ", ".join(_where(d) for d in placed))
        for d in decs:
            if not d.accepted:
                parts.append(f"{_where(d)} rejected: {d.reason}")
        if not parts and report.match is not None:
            ref_index = next((k for k, r in enumerate(refs) if r.id == ref.id), None)
            gated = [r for r in report.match.rejected if r.ref_index == ref_index]
            gated.sort(key=lambda r: -r.similarity)
            parts = [f"obj {r.object_index} not a candidate (similarity {r.similarity:.2f}): {r.reason}" for r in gated[:2]]
        result = "; ".join(parts) if parts else "no candidate"
        rows.append({
            "reference": ref.id, "label": ref.label, "candidates": len(decs), "result": result,
            "fitness": "" if best is None or best.fitness is None else f"{best.fitness:.2f}",
            "registrar": "" if best is None or best.registrar is None else f"{best.registrar}@{best.voxel_size:g}",
            "attempts": sum(d.attempts for d in decs),
            "time_s": f"{sum(d.runtime_s for d in decs):.1f}",
        })
    return rows


def print_summary(report: RefineReport, refs, console=None) -> None:
    from rich.console import Console
    from rich.table import Table

    import sys

    console = console or Console(width=None if sys.stdout.isatty() else 150)
    table = Table(title=f"Reference refinement ({report.rule} matching, {report.runtime_s:.1f} s)")
    for col, kw in (("reference", {}), ("label", {}), ("candidates", {"justify": "right"}),
                    ("result", {"overflow": "fold"}), ("fitness", {"justify": "right"}),
                    ("registrar", {}), ("attempts", {"justify": "right"}), ("time_s", {"justify": "right"})):
        table.add_column(col, **kw)
    for row in summary_rows(report, refs):
        table.add_row(*(str(row[k]) for k in ("reference", "label", "candidates", "result", "fitness",
                                              "registrar", "attempts", "time_s")))
    console.print(table)
    console.print(f"{len(report.placements)} placement(s), {len(report.rejected)} rejection(s), "
                  f"{report.n_attempts} registration attempt(s)")
    for idx, why in report.skipped_objects:
        console.print(f"[yellow]object {idx} skipped: {why}[/yellow]")
