"""`python -m conceptgraphs_refobj.eval.compare before=BEFORE.json after=AFTER.json`: metrics side
by side (the JSON files `python -m conceptgraphs_refobj.evaluate ... out=` writes)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import InputError

USAGE = "python -m conceptgraphs_refobj.eval.compare before=BEFORE.json after=AFTER.json"
KEYS = ("miou", "giou", "unmatched", "n_gt", "orphans", "n_pred")


def _metrics(path: str) -> dict:
    p = Path(path)
    try:
        m = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(p, f"not a metrics JSON file ({type(exc).__name__}: {exc})") from None
    missing = [k for k in KEYS if not isinstance(m, dict) or k not in m]
    if missing:
        raise InputError(p, f"lacks {', '.join(missing)} (write it with conceptgraphs_refobj.evaluate ... out=)")
    return m


def main(argv: list[str] | None = None) -> int:
    from ..cli import parse_kv, run_command

    def body():
        args = parse_kv(argv, {"before": None, "after": None}, required=("before", "after"))
        a, b = _metrics(args["before"]), _metrics(args["after"])
        print(f"{'':10s} {'mIoU':>7s} {'gIoU':>7s} {'unmatched':>10s} {'orphans':>8s}")
        for name, m in (("before", a), ("after", b)):
            print(f"{name:10s} {m['miou']:7.3f} {m['giou']:7.3f} {m['unmatched']:>4d}/{m['n_gt']:<5d} "
                  f"{m['orphans']:>3d}/{m['n_pred']}")
        print(f"{'change':10s} {b['miou'] - a['miou']:+7.3f} {b['giou'] - a['giou']:+7.3f}")
        return 0

    return run_command("eval.compare", USAGE, body)


if __name__ == "__main__":
    sys.exit(main())
