"""The small commands that are not Hydra apps share one key=value parser: a mistyped key is
refused (exit 2, one error line naming it, and the usage), never silently ignored."""

from __future__ import annotations

import pytest

from conceptgraphs_refobj.cli import UsageError, as_bool, parse_kv

pytestmark = pytest.mark.quick


def test_parse_kv_refuses_unknown_repeated_bare_and_missing():
    known = {"out": None, "seed": 0}
    assert parse_kv(["out=x"], known, required=("out",)) == {"out": "x", "seed": "0"}
    with pytest.raises(UsageError, match="unknown key 'sed' \\(did you mean 'seed'\\?\\)"):
        parse_kv(["out=x", "sed=1"], known)
    with pytest.raises(UsageError, match="'seed' given twice"):
        parse_kv(["seed=1", "seed=2"], known)
    with pytest.raises(UsageError, match="'oops' is not key=value"):
        parse_kv(["oops"], known)
    with pytest.raises(UsageError, match="missing out="):
        parse_kv([], known, required=("out",))
    with pytest.raises(UsageError, match="not true or false"):
        as_bool({"progress": "maybe"}, "progress")


@pytest.mark.parametrize("module,argv,match", [
    ("conceptgraphs_refobj.map", ["dataset=d", "out=o", "strid=4"], "unknown key 'strid' (did you mean 'stride'?)"),
    ("conceptgraphs_refobj.map", ["dataset=d", "out=o", "stride=abc"], "stride='abc' is not an integer"),
    ("conceptgraphs_refobj.map", ["out=o"], "missing dataset="),
    ("conceptgraphs_refobj.aggregate", ["work_dir=w", "render=false"], "unknown key 'render' (did you mean 'renders'?)"),
    ("conceptgraphs_refobj.synth.replica", ["scene=room9"], "unknown scene 'room9'"),
    ("conceptgraphs_refobj.synth.replica", ["frame=10"], "unknown key 'frame' (did you mean 'frames'?)"),
    ("conceptgraphs_refobj.synth.example", ["sed=1"], "unknown key 'sed'"),
    ("conceptgraphs_refobj.eval.placements", ["refined=a", "truth=b", "extra=1"], "unknown key 'extra'"),
    ("conceptgraphs_refobj.eval.compare", ["before=a.json"], "missing after="),
    ("conceptgraphs_refobj.eval.compare", ["before=a.json", "after=b.json", "aftr=c"], "unknown key 'aftr'"),
    ("conceptgraphs_refobj.training.predator", ["iteration=5"], "unknown key 'iteration' (did you mean 'iterations'?)"),
    ("conceptgraphs_refobj.training.predator", ["overfit=maybe"], "overfit='maybe' is not true or false"),
    ("conceptgraphs_refobj.registration.predator.features", ["weights=w", "source=s", "target=t", "out=o", "limts=1"],
     "unknown key 'limts'"),
])
def test_commands_refuse_mistyped_keys(module, argv, match, capsys):
    import importlib

    main = importlib.import_module(module).main
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and "usage:" in err and "Traceback" not in err


def test_compare_names_a_missing_or_foreign_metrics_file(tmp_path, capsys):
    from conceptgraphs_refobj.eval.compare import main

    assert main([f"before={tmp_path / 'a.json'}", f"after={tmp_path / 'b.json'}"]) == 2
    assert "a.json: no such file" in capsys.readouterr().err
    (tmp_path / "a.json").write_text('{"miou": 0.5}')
    (tmp_path / "b.json").write_text("not json")
    assert main([f"before={tmp_path / 'a.json'}", f"after={tmp_path / 'b.json'}"]) == 2
    assert "a.json: lacks giou" in capsys.readouterr().err
