"""The small commands that are not Hydra apps share one key=value parser: a mistyped key is
refused (exit 2, one error line naming it, and the usage), never silently ignored."""

from __future__ import annotations

import pytest

from conceptgraphs_refobj.cli import UsageError, as_bool, parse_kv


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
])
def test_commands_refuse_mistyped_keys(module, argv, match, capsys):
    import importlib

    main = importlib.import_module(module).main
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and "usage:" in err and "Traceback" not in err
