"""The offline text embedder: our numpy forward pass of all-MiniLM-L6-v2 (the default backend)
against sentence-transformers running the same model folder, its determinism, and its errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from support import SHARED_DATA

def _texts() -> list[str]:
    """Words people and detectors use: the bench's wordings, the vocabulary's concepts, the
    real scans' NYU40 class names, generic names, an empty label, accents and punctuation."""
    from conceptgraphs_refobj import vocab
    from conceptgraphs_refobj.synth.scannet import WORDINGS

    texts = [w for ws in WORDINGS.values() for w in ws]
    texts += sorted({w for ws in vocab.CONCEPTS.values() for w in ws} | set(vocab.CONCEPTS))
    names = SHARED_DATA / "scannet_scenes" / "nyu40.json"
    if names.exists():
        texts += list(json.loads(names.read_text())["nyu40_names"])
    texts += ["", "object", "furniture", "an image of a dining chair", "Ça, c'est un café-crème!",
              "a very long description of a wooden kitchen table with four legs " * 25]
    return list(dict.fromkeys(texts))


@pytest.fixture(scope="module")
def numpy_embedder():
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    return SentenceEmbedder()


def test_numpy_forward_pass_agrees_with_sentence_transformers(numpy_embedder):
    """Every text's vector within 1e-6 of sentence-transformers' (float32, one thread) and
    every similarity between them within 1e-6: the rules' windows are 0.02 and wider."""
    pytest.importorskip("sentence_transformers")
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    texts = _texts()
    assert len(texts) > 150
    ours = numpy_embedder.embed_texts(texts).astype(np.float64)
    theirs = SentenceEmbedder(backend="sentence_transformers").embed_texts(texts).astype(np.float64)
    assert ours.shape == theirs.shape == (len(texts), 384)
    assert np.abs(ours - theirs).max() < 1e-6
    assert np.abs(ours @ ours.T - theirs @ theirs.T).max() < 1e-6
    # and the model's meaning: a couch is nearer a sofa than a toilet is
    a, b, c = numpy_embedder.embed_texts(["couch", "sofa", "toilet"])
    assert a @ b > a @ c + 0.2


@pytest.mark.quick
def test_loading_the_numpy_backend_imports_neither_torch_nor_transformers():
    code = ("import sys; from conceptgraphs_refobj.embed.sentence import SentenceEmbedder; "
            "v = SentenceEmbedder().embed_texts(['chair', 'table']); assert v.shape == (2, 384); "
            "print(sorted(m for m in ('torch', 'transformers', 'sentence_transformers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.quick
def test_numpy_embeddings_do_not_depend_on_the_blas_thread_count(numpy_embedder):
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    texts = _texts()
    outs = []
    for n in (1, 2):
        with threadpoolctl.threadpool_limits(n):
            outs.append(SentenceEmbedder().embed_texts(texts))
    assert np.array_equal(outs[0], outs[1])


@pytest.mark.quick
def test_a_text_gets_the_same_vector_alone_and_among_others(numpy_embedder):
    """No padding: a text's tokens never meet another text's, so its vector does not depend on
    the batch it came in (to float32, the precision the embedder returns)."""
    texts = _texts()
    encoder = numpy_embedder._load()
    together = encoder.encode(texts).astype(np.float32)
    alone = np.stack([encoder.encode([t])[0] for t in texts[:40]]).astype(np.float32)
    assert np.abs(together[:40] - alone).max() < 1e-7


def _model_folder() -> str:
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    return str(SentenceEmbedder()._resolve_path())


@pytest.mark.quick
def test_a_broken_model_folder_is_named_in_the_error(tmp_path):
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder
    from conceptgraphs_refobj.errors import ConfigError

    folder = tmp_path / "model"
    shutil.copytree(_model_folder(), folder)
    (folder / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    with pytest.raises(ConfigError, match=r"model\.safetensors: not a readable \.safetensors file"):
        SentenceEmbedder(model_path=str(folder)).embed_texts(["chair"])
    (folder / "config.json").write_text(json.dumps({"model_type": "gpt2", "hidden_act": "gelu"}))
    with pytest.raises(ConfigError, match=r"config\.json: this encoder runs BERT models"):
        SentenceEmbedder(model_path=str(folder)).embed_texts(["chair"])
    with pytest.raises(ConfigError, match="does not exist"):
        SentenceEmbedder(model_path=str(tmp_path / "nowhere")).embed_texts(["chair"])
    with pytest.raises(ConfigError, match="embedder.backend must be one of"):
        SentenceEmbedder(backend="onnx")


def test_the_record_does_not_depend_on_the_similaritys_last_digits(refined_example, example_copy):
    """Two embedders of one model (numpy and torch, CPU and GPU) differ in the 7th digit; the
    refined record lists the same decisions in the same order (it listed them by exact
    similarity, so ties of 1.0 against 0.9999999 reordered the placements). The plain run is
    the session's default job on the example."""
    from support import refine_job

    def strip(rec):
        return {key: [{k: v for k, v in d.items() if k not in ("similarity", "runtime_s")} for d in rec[key]]
                for key in ("placements", "rejected")}

    plain = refined_example.record
    nudged, _ = refine_job(example_copy, "nudged.pkl.gz", ["embedder._target_=support.nudged_embedder"])
    sims = [(a["similarity"], b["similarity"]) for a, b in zip(plain["placements"], nudged["placements"])]
    assert any(a != b for a, b in sims), "the nudge must change the similarities, or the test proves nothing"
    assert max(abs(a - b) for a, b in sims) < 1e-5
    assert strip(plain) == strip(nudged)
