"""The stage on a real scan with known truth: ScanNet scene0470_00 with Scan2CAD's CAD models.

    python bench/real_scan.py [--data ../shared/data/scan2cad_scene0470_00] [--seeds 0,1,2]
                              [--kinds approximate,exact] [--declare-up] [overrides ...]

Two data kinds from the one real scan:
* `approximate`: the shared case as it is, the 7 Scan2CAD CAD models as references (category
  look-alikes of the scanned furniture, 2-4.5 cm off its surface);
* `exact`: references cut from the scan itself (`eval.scan2cad.exact_variant`: each annotated
  object's real points, resampled, moved to a frame of its own, labelled as a user would
  type it: "dining chair", "waste bin"), the map keeping one partial segment per object.

`--declare-up`: every reference declares its `up` axis (the CAD models: +y, ShapeNet's up; the
exact references: the scan's +z in their own frame), as a user may in refs.yaml; then the
verifier's tilt check and upright alternates apply, and a registrar with `gravity: auto`
(`registrar.gravity=auto`) registers with 4 degrees of freedom (yaw and translation).

Runs `python -m conceptgraphs_refobj.refine` as a user would (the default config, composed
by Hydra; extra arguments are overrides, e.g. `seed=3` or `matcher.feature=none`), then
compares every placement with `truth.json`:

* per reference: placed or not, on which object, rotation error (symmetry-aware, from the
  CAD's declared `sym` about its y axis), centre error, fitness / coverage / quality, time;
* a reference placed on an object that is not its own is a **wrong object**; on its own
  object, beyond 20 deg / 20 cm (Scan2CAD's rule) a **wrong pose**;
* for a wrong object that Scan2CAD aligned another CAD to, the pose against that CAD's truth
  (the ShapeNet models share one canonical frame): a look-alike in the right pose;
* the counts within 20 deg / 20 cm and 10 deg / 10 cm, and gIoU / mIoU before and after
  against the case's `gt.npz` (the aligned CAD models, complete).

Exits 0; skips with a message when the data folder is absent.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "data" / "scan2cad_scene0470_00"


def run_case(data: Path, overrides: list[str], out: Path) -> tuple[dict, float]:
    """The refine job on the case, composed like the command line; (refobj record, seconds)."""
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.refine import run

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="refine_app", overrides=[f"map={data / 'map.pkl.gz'}", f"refs={data / 'refs'}",
                                                           f"out={out}", "progress=false", *overrides])
    t0 = time.perf_counter()
    rec = run(cfg)
    return rec, time.perf_counter() - t0


def with_declared_up(data: Path, out: Path, up=(0, 1, 0)) -> Path:
    """The case with every reference declaring `up` (a folder of links beside a new refs.yaml)."""
    import yaml

    (out / "refs").mkdir(parents=True, exist_ok=True)
    for name in ("map.pkl.gz", "truth.json", "gt.npz"):
        (out / name).symlink_to((data / name).resolve())
    manifest = yaml.safe_load((data / "refs" / "refs.yaml").read_text())
    for entry in manifest["references"]:
        entry["up"] = list(up)
        (out / "refs" / entry["file"]).symlink_to((data / "refs" / entry["file"]).resolve())
    (out / "refs" / "refs.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return out


def attempts(rec: dict) -> int:
    """Registration attempts of the run (every pair's, placed or not)."""
    return sum(int(p.get("attempts", 0)) for p in rec.get("placements", []) + rec.get("rejected", []))


def score_case(data: Path, rec: dict, refined: Path) -> dict:
    from conceptgraphs_refobj.eval.scan2cad import score_case as score

    return score(data, rec, refined)


def print_report(res: dict, seconds: float) -> None:
    print(f"{'reference':12s} {'own obj':>7s} {'placed on':10s} {'rot':>7s} {'centre':>8s} {'fit':>5s} "
          f"{'cov':>5s} {'qual':>5s}  status")
    for r in res["rows"]:
        on = ",".join(map(str, r["placed_on"])) or "-"
        rot = "" if r["rot"] is None else f"{r['rot']:6.1f}°"
        tr = "" if r["trans"] is None else f"{r['trans'] * 100:6.1f}cm"
        f = lambda v: "" if v is None else f"{v:.2f}"  # noqa: E731
        print(f"{r['ref']:12s} {r['object']:7d} {on:10s} {rot:>7s} {tr:>8s} {f(r['fitness']):>5s} "
              f"{f(r['coverage']):>5s} {f(r['quality']):>5s}  {r['status']}")
        for w in r.get("wrong_objects", []):
            print(f"{'':12s} {'':7s} wrong object: {w}")
        if r["status"] == "not placed" and r["note"]:
            print(f"{'':12s} {'':7s} own object rejected: {r['note'][:110]}")
    b, a = res["before"], res["after"]
    print(f"\nwithin 20 deg / 20 cm: {res['within_20']}/{res['n']}   within 10 deg / 10 cm: {res['within_10']}/{res['n']}"
          f"   wrong poses: {res['wrong_pose']}   on a wrong object: {res['wrong_object']}"
          f"   placements: {res['placements']}")
    print(f"{'':8s}{'mIoU':>8s}{'gIoU':>8s}  unmatched  orphans")
    for name, m in (("before", b), ("after", a)):
        print(f"{name:8s}{m['miou']:8.3f}{m['giou']:8.3f}  {m['unmatched']:>4d}/{m['n_gt']:<4d}  {m['orphans']:>3d}/{m['n_pred']}")
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024     # workers are children
    print(f"refine run: {seconds:.1f} s   peak RSS {peak:.0f} MB (the largest process: this one or a worker)")


def confusion(res: dict) -> dict:
    """Per reference on its own object: right pose placed, not placed; wrong pose placed;
    placements on another object (look-alike identity swaps or worse)."""
    rows = res["rows"]
    missed = [r for r in rows if r["rot"] is None]
    return {"right placed": sum(r["status"] in ("right", "right + wrong object") for r in rows),
            "not placed": len(missed),
            "right pose refused": sum(r["rejected_pose_right"] is True for r in missed),
            "wrong pose refused": sum(r["rejected_pose_right"] is False for r in missed),
            "wrong pose placed": res["wrong_pose"], "on another object": res["wrong_object"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT)
    ap.add_argument("--seeds", default="0", help="comma-separated stage seeds")
    ap.add_argument("--kinds", default="approximate,exact")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--declare-up", action="store_true", help="references declare their up axis")
    ap.add_argument("--keep", type=Path, default=None,
                    help="copy each refined map here (refined_<kind>_<seed>.pkl.gz) for inspection")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if not (args.data / "truth.json").exists():
        print(f"skipped: {args.data} not found (the shared Scan2CAD case is not part of a user's checkout)")
        return 0
    import open3d as o3d

    from conceptgraphs_refobj.eval.scan2cad import exact_variant

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    summary, dump = [], []
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cases = {"approximate": with_declared_up(args.data, Path(tmp) / "approximate") if args.declare_up
                 else args.data}
        if "exact" in args.kinds:
            cases["exact"] = exact_variant(args.data, Path(tmp) / "exact", seed=0, declare_up=args.declare_up)
        for kind in args.kinds.split(","):
            for seed in [int(s) for s in args.seeds.split(",")]:
                out = Path(tmp) / f"refined_{kind}_{seed}.pkl.gz"
                rec, seconds = run_case(cases[kind], [f"seed={seed}", *args.overrides], out)
                res = score_case(cases[kind], rec, out)
                if args.keep:
                    shutil.copyfile(out, args.keep / out.name)
                print(f"\n== {kind} references, seed {seed} ==")
                print_report(res, seconds)
                res["attempts"] = attempts(rec)
                summary.append((kind, seed, res, seconds))
                dump.append({"kind": kind, "seed": seed, **res, "seconds": seconds})
    print("\nper reference on its own object: right placed | not placed (of which the refused pose was right /"
          " wrong / no pose) | wrong pose placed; placements on another object")
    print(f"{'kind':12s} {'seed':>4s} {'right placed':>13s} {'not placed':>11s} {'(right/wrong)':>14s} {'wrong pose':>11s} "
          f"{'other object':>13s} {'<=20deg/20cm':>13s} {'<=10deg/10cm':>13s} {'gIoU before':>12s} {'after':>6s} {'s':>6s}"
          f" {'attempts':>8s}")
    for kind, seed, res, seconds in summary:
        c = confusion(res)
        rw = f"{c['right pose refused']}/{c['wrong pose refused']}"
        print(f"{kind:12s} {seed:4d} {c['right placed']:>10d}/{res['n']:<2d} {c['not placed']:>11d} {rw:>14s} "
              f"{c['wrong pose placed']:>11d} {c['on another object']:>13d} {res['within_20']:>10d}/{res['n']:<2d} "
              f"{res['within_10']:>10d}/{res['n']:<2d} {res['before']['giou']:12.3f} {res['after']['giou']:6.3f} "
              f"{seconds:6.1f} {res['attempts']:8d}")
    if args.json:
        args.json.write_text(json.dumps(dump, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
