"""Human-readable summary of a RefineReport (rich table, plain text when piped)."""

from __future__ import annotations

from .errors import ConfigError
from .stage import RefineReport

SUMMARY_REFUSALS = 3     # refusals the printed summary names per reference (conf/refine/on.yaml's default)


def summary_refusals(cfg) -> int:
    """`summary_refusals` of a stage node (refusals named per reference in the printed summary;
    -1: all) as an integer >= -1, or a ConfigError (checked before the stage runs, not after);
    no node: the default."""
    value = SUMMARY_REFUSALS if cfg is None else cfg.get("summary_refusals", SUMMARY_REFUSALS)
    if isinstance(value, bool) or not isinstance(value, int) or value < -1:
        raise ConfigError(f"summary_refusals must be a whole number of refusals (-1: all), got {value!r}")
    return value


def _where(d) -> str:
    """A decision's object as a person reads it: `obj 17`, `obj 17+21` for a group of pieces, or
    `the rest of obj 17` for what a split left of it."""
    if d.rest_of is not None:
        return f"the rest of obj {d.rest_of}"
    return "obj " + ("+".join(str(m) for m in d.members) if d.members else str(d.object_index))


def _closeness(d) -> float:
    """How near a refused pair came: the share of the model its best pose explains, quality x
    coverage (a small patch explained well is no near miss; a whole object explained well is);
    -1 for a pair with no pose."""
    if d.quality is None or d.coverage is None:
        return -1.0
    return float(d.quality) * float(d.coverage)


def summary_rows(report: RefineReport, refs, refusals: int = SUMMARY_REFUSALS) -> list[dict]:
    """One row per reference. `refusals`: how many refused candidates a row names, the nearest
    misses first (`_closeness`); the rest are counted (negative: all). Every refusal and its
    reason is in the record written into the refined map (`refobj.rejected`)."""
    rows = []
    for ref in refs:
        decs = [d for d in report.decisions if d.ref.id == ref.id]
        placed = [d for d in decs if d.accepted]
        best = max(decs, key=lambda d: (d.accepted, d.quality if d.quality is not None else -1.0), default=None)
        parts = []
        if placed:
            parts.append("placed on " + ", ".join(_where(d) for d in placed))
        refused = sorted((d for d in decs if not d.accepted), key=_closeness, reverse=True)
        shown = refused if refusals < 0 else refused[:refusals]
        parts += [f"{_where(d)} rejected: {d.reason}" for d in shown]
        if len(refused) > len(shown):
            more = len(refused) - len(shown)
            parts.append(f"{more} more candidate{'s' if more > 1 else ''} refused")
        if not parts and report.match is not None:
            ref_index = next((k for k, r in enumerate(refs) if r.id == ref.id), None)
            gated = [r for r in report.match.rejected if r.ref_index == ref_index]
            gated.sort(key=lambda r: -r.similarity)
            parts = [f"obj {r.object_index} not a candidate (similarity {r.similarity:.2f}): {r.reason}" for r in gated[:2]]
        result = "; ".join(parts) if parts else "no candidate"
        rows.append({
            "reference": ref.id, "label": ref.label, "candidates": len(decs), "result": result,
            "quality": "" if best is None or best.quality is None else f"{best.quality:.2f}",
            "registrar": "" if best is None or best.registrar is None else f"{best.registrar}@{best.voxel_size:g}",
            "attempts": sum(d.attempts for d in decs),
            "time_s": f"{sum(d.runtime_s for d in decs):.1f}",
        })
    return rows


def print_summary(report: RefineReport, refs, console=None, refusals: int = SUMMARY_REFUSALS) -> None:
    """The summary table (`summary_rows`), then the counts; `refusals` as there."""
    from rich.console import Console
    from rich.table import Table

    import sys

    console = console or Console(width=None if sys.stdout.isatty() else 150)
    table = Table(title=f"Reference refinement ({report.rule} matching, {report.runtime_s:.1f} s)")
    for col, kw in (("reference", {}), ("label", {}), ("candidates", {"justify": "right"}),
                    ("result", {"overflow": "fold"}), ("quality", {"justify": "right"}),
                    ("registrar", {}), ("attempts", {"justify": "right"}), ("time_s", {"justify": "right"})):
        table.add_column(col, **kw)
    for row in summary_rows(report, refs, refusals):
        table.add_row(*(str(row[k]) for k in ("reference", "label", "candidates", "result", "quality",
                                              "registrar", "attempts", "time_s")))
    console.print(table)
    console.print(f"{len(report.placements)} placement(s), {len(report.rejected)} rejection(s), "
                  f"{report.n_attempts} registration attempt(s)")
    for idx, why in report.skipped_objects:
        console.print(f"[yellow]object {idx} skipped: {why}[/yellow]")
