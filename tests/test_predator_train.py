"""The PREDATOR trainer learns (single-pair overfit) and resumes where it stopped."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conceptgraphs_refobj.training import predator as T  # noqa: E402


def _small(**kw) -> T.TrainConfig:
    base = dict(scene="", p_generic=1.0, threads=1, seed=0)
    base.update(kw)
    return T.TrainConfig(**base)


def test_feature_match_recall_definition():
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.5, 0.5, (200, 3))
    Tm = np.eye(4)
    Tm[:3, 3] = [1.0, 2.0, 3.0]
    tgt = src + Tm[:3, 3]
    feats = rng.normal(size=(200, 8))
    assert T.feature_match_recall(feats, feats, src, tgt, Tm) == 1.0      # identical features: all right
    perm = rng.permutation(200)
    assert T.feature_match_recall(feats, feats[perm], src, tgt, Tm) < 0.1  # shuffled: almost all wrong
    far = tgt + 10.0                                                        # no overlap at all
    assert T.feature_match_recall(feats, feats, src, far, Tm) == 0.0


def test_overfit_single_pair_reaches_high_recall():
    """A broken loss (wrong sign, wrong positives, wrong frame) stays near the initial ~1 %."""
    cfg = _small(overfit=True, iterations=40, log_every=20, overfit_points=300, seed=0)
    result = T.overfit(cfg, verbose=False)
    curve = [r["recall"] for r in result["curve"]]
    assert [r["iteration"] for r in result["curve"]] == [0, 20, 40]
    assert result["initial_recall"] < 0.2
    assert result["final_recall"] >= 0.9, curve
    assert result["final_recall"] - result["initial_recall"] >= 0.7, curve
    assert result["curve"][-1]["circle"] < result["curve"][0]["circle"]


def test_training_works_when_the_caller_turned_gradients_off():
    """ConceptGraphs' scripts call torch.set_grad_enabled(False) at import; the trainer still learns."""
    previous = torch.is_grad_enabled()
    torch.set_grad_enabled(False)
    try:
        result = T.overfit(_small(overfit=True, iterations=2, log_every=1, overfit_points=300, seed=0), verbose=False)
    finally:
        torch.set_grad_enabled(previous)
    assert len(result["curve"]) >= 2 and np.isfinite(result["curve"][-1]["loss"])


def test_cli_overfit_flag_and_unknown_keys():
    cfg = T.parse_args(["overfit=true", "iterations=3", "log_every=1"])
    assert cfg.overfit is True and cfg.iterations == 3
    assert T.parse_args(["overfit=false"]).overfit is False
    from conceptgraphs_refobj.cli import UsageError

    with pytest.raises(UsageError, match="did you mean 'overfit'"):
        T.parse_args(["overfitt=true"])
    with pytest.raises(UsageError, match="not true or false"):
        T.parse_args(["overfit=maybe"])
    with pytest.raises(UsageError, match="not an integer"):
        T.parse_args(["iterations=many"])
    assert T.main(["iterations=many"]) == 2


def _train_cfg(out, iterations):
    return _small(out=str(out), iterations=iterations, save_every=2, val_every=10_000, val_pairs=0,
                  pair_points=200, log_every=1)


def test_resume_continues_from_saved_iteration(tmp_path, capsys):
    straight = tmp_path / "straight"
    T.train(_train_cfg(straight, 4))

    resumed = tmp_path / "resumed"
    first = T.train(_train_cfg(resumed, 2))
    assert first["iterations"] == 2
    capsys.readouterr()
    second = T.train(_train_cfg(resumed, 4))
    assert "resuming" in capsys.readouterr().out
    assert second["iterations"] == 4

    a = torch.load(straight / "last.pt", map_location="cpu", weights_only=False)
    b = torch.load(resumed / "last.pt", map_location="cpu", weights_only=False)
    assert a["iteration"] == b["iteration"] == 4
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 4
    for key, value in a["state_dict"].items():
        assert torch.allclose(value, b["state_dict"][key], atol=1e-5), key
    # the resumed run logged iterations 3 and 4 only once each, after the first run's 1 and 2
    import json

    its = [json.loads(line)["iteration"] for line in (resumed / "log.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3, 4]


def test_a_finished_run_is_not_rewound_and_another_runs_last_checkpoint_is_refused(tmp_path, capsys):
    """Re-running a finished run with fewer iterations once wrote `last.pt` at the smaller count
    with the later weights (a later resume replayed iterations on them); resuming a folder whose
    `last.pt` another run wrote (another seed) once took its weights silently. Intervals of 0
    divided by zero after the first step."""
    from conceptgraphs_refobj.cli import UsageError

    run = tmp_path / "run"
    T.train(_train_cfg(run, 2))
    before = (run / "last.pt").read_bytes()
    capsys.readouterr()
    assert T.train(_train_cfg(run, 1))["iterations"] == 2
    assert "nothing to do" in capsys.readouterr().out and (run / "last.pt").read_bytes() == before
    other = _train_cfg(run, 4)
    other.seed = 7
    with pytest.raises(UsageError, match="last.pt is a run with seed=0, not 7"):
        T.train(other)
    for key in ("val_every", "save_every"):
        bad = _train_cfg(tmp_path / key, 2)
        setattr(bad, key, 0)
        with pytest.raises(UsageError, match=f"{key} must be at least 1"):
            T.train(bad)
