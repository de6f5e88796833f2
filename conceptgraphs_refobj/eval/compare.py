"""`python -m conceptgraphs_refobj.eval.compare BEFORE.json AFTER.json`: metrics side by side."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m conceptgraphs_refobj.eval.compare BEFORE.json AFTER.json", file=sys.stderr)
        return 2
    a, b = (json.loads(Path(p).read_text()) for p in argv)
    print(f"{'':10s} {'mIoU':>7s} {'gIoU':>7s} {'unmatched':>10s} {'orphans':>8s}")
    for name, m in (("before", a), ("after", b)):
        print(f"{name:10s} {m['miou']:7.3f} {m['giou']:7.3f} {m['unmatched']:>4d}/{m['n_gt']:<5d} {m['orphans']:>3d}/{m['n_pred']}")
    print(f"{'change':10s} {b['miou'] - a['miou']:+7.3f} {b['giou'] - a['giou']:+7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
