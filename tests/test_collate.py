"""SeeTrekCollator in DataLoaders (workers, error policies) and the on-disk analysis cache."""

import json
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from seetrek_torch import DetectorError, InputError, ItemError, SeeTrek, SeeTrekCollator, SeeTrekResult
from seetrek_torch.pipeline.cache import AnalysisCache, content_hash, encode_cached
from seetrek_torch.collate import ResultBatch, UniformFrames
from seetrek_torch.encoding.presets import config_from_preset

SETTINGS = dict(keyframes=4, detector_size=320)
try:
    from tiny_hf import FAMILIES
except ImportError:  # no transformers: the processor tests skip
    FAMILIES = ("qwen2_5_vl",)


@pytest.fixture(scope="module")
def seetrek(built_detector):
    return SeeTrek(**SETTINGS)


def _items(videos, answers=True):
    questions = [("How many chairs are in the room?", "3"), ("What is the distance between the sofa and the table?", "2.5")]
    return [{"video": str(v), "question": q, **({"answer": a} if answers else {}), "id": f"{v.stem}-{i}"}
            for v in videos for i, (q, a) in enumerate(questions)]


def test_without_processor_a_batch_is_a_list_of_results(seetrek, short_videos, analysis_cache_dir):
    collate = SeeTrekCollator(seetrek, cache_dir=analysis_cache_dir)
    items = _items(short_videos[:1])
    items[1] = {"video": torch.zeros(8, 3, 48, 64, dtype=torch.uint8), "question": "Is it dark?", "bounds": (0.0, 1.0)}
    with pytest.warns(UserWarning, match="falling back to uniform"):  # a blank video has no known poses
        batch = collate(items)
    assert isinstance(batch, ResultBatch) and all(isinstance(r, SeeTrekResult) for r in batch)
    assert batch[0].prompt.endswith("\nHow many chairs are in the room?") and batch[1].prompt.endswith("\nIs it dark?")
    assert batch.info.names == ["walk_300-0", "tensor"] and batch.info.answers == ["3", None]
    assert batch.info.skipped == [] and batch.info.fallbacks == []


@pytest.mark.parametrize("name", FAMILIES)
def test_dataloader_with_two_workers_yields_model_ready_batches(name, built_detector, short_videos, analysis_cache_dir):
    pytest.importorskip("transformers")
    from tiny_hf import build
    from transformers import BatchFeature

    processor, model = build(name)
    collate = SeeTrekCollator(SeeTrek(config_from_preset(name, **SETTINGS)), processor, cache_dir=analysis_cache_dir)
    # a timeout turns a deadlocked worker into a failure
    loader = DataLoader(_items(short_videos), batch_size=2, num_workers=2, collate_fn=collate, timeout=300)
    batches = list(loader)
    assert len(batches) == 2
    for batch in batches:
        assert isinstance(batch, BatchFeature) and batch["input_ids"].shape[0] == 2
        assert batch.info.answers == ["3", "2.5"] and len(batch.info.names) == 2
        out = model(**batch)
        assert torch.isfinite(out.loss) and (batch["labels"] != -100).any()
    open_prompts = SeeTrekCollator(collate.seetrek, processor, cache_dir=analysis_cache_dir, labels=False)
    batch = open_prompts(_items(short_videos[:1]))
    assert "labels" not in batch and batch.info.answers == ["3", "2.5"]
    assert model.generate(**batch, max_new_tokens=2, do_sample=False).shape[0] == 2


def test_on_error_raise_names_the_item(seetrek, short_videos, corrupt_video):
    items = [{"video": str(short_videos[0]), "question": "q"}, {"video": str(corrupt_video), "question": "q"}]
    with pytest.raises(ItemError, match=r"item 1 \(corrupt.mp4\)") as caught:
        SeeTrekCollator(seetrek)(items)
    assert caught.value.name == "corrupt.mp4" and "cannot be read" in str(caught.value)
    loader = DataLoader(items[1:], batch_size=1, num_workers=1, collate_fn=SeeTrekCollator(seetrek), timeout=300)
    with pytest.raises(ItemError, match="corrupt.mp4"):  # re-raised from the worker
        next(iter(loader))
    with pytest.raises(ItemError, match="'question' must be a str"):
        SeeTrekCollator(seetrek)([{"video": str(short_videos[0])}])


def test_on_error_skip_drops_and_records_the_item(seetrek, short_videos, corrupt_video, analysis_cache_dir):
    items = [{"video": str(corrupt_video), "question": "q", "id": "bad"}, {"video": str(short_videos[0]), "question": "q"}]
    collate = SeeTrekCollator(seetrek, on_error="skip", cache_dir=analysis_cache_dir)
    with pytest.warns(UserWarning, match=r"skipping item 0 \(bad\)"):
        batch = collate(items)
    assert len(batch) == 1 and batch.info.names == ["walk_300.mp4"]
    assert [(s.index, s.name) for s in batch.info.skipped] == [(0, "bad")] and "cannot be read" in batch.info.skipped[0].error
    with pytest.warns(UserWarning):
        empty = collate(items[:1])
    assert len(empty) == 0 and len(empty.info.skipped) == 1


def test_on_error_uniform_falls_back_to_plain_frames(seetrek, short_videos, corrupt_video, monkeypatch):
    pytest.importorskip("transformers")
    from tiny_hf import build

    processor, model = build("internvl3")
    collate = SeeTrekCollator(SeeTrek(config_from_preset("internvl3", **SETTINGS)), processor, on_error="uniform")
    monkeypatch.setattr(collate.seetrek, "analyze", lambda video: (_ for _ in ()).throw(InputError("no features")))
    items = [{"video": str(short_videos[0]), "question": "How many chairs?", "answer": "3", "bounds": (0.5, 1.5)}]
    with pytest.warns(UserWarning, match="no features"):
        results = SeeTrekCollator(collate.seetrek, on_error="uniform")(items)
    fallback = results[0]
    assert isinstance(fallback, UniformFrames) and results.info.fallbacks == [0]
    assert fallback.keyframes.shape == (4, 3, 120, 160) and fallback.prompt == "How many chairs?"
    assert fallback.keyframe_indices.tolist() == [15, 25, 35, 45]  # evenly over 0.5 s..1.5 s at 30 fps
    with pytest.warns(UserWarning):
        batch = collate(items)
    assert int((batch["input_ids"] == processor.image_token_id).sum()) == 4 * processor.image_seq_length
    assert torch.isfinite(model(**batch).loss)
    with pytest.raises(ItemError, match="uniform fallback cannot read frames"):
        collate([{"video": str(corrupt_video), "question": "q"}])


def test_setup_errors_are_not_item_errors(short_videos, tmp_path):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    collate = SeeTrekCollator(SeeTrek(detector=str(broken)), on_error="skip")
    with pytest.raises(DetectorError, match="broken.onnx"):
        collate([{"video": str(short_videos[0]), "question": "q"}])


def test_workers_get_their_own_detector_with_a_share_of_the_cores(seetrek, short_videos, analysis_cache_dir, monkeypatch):
    collate = SeeTrekCollator(seetrek, cache_dir=analysis_cache_dir)
    collate._pid = -1  # as if forked into a worker
    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: type("Info", (), {"num_workers": 64})())
    collate(_items(short_videos[:1], answers=False)[:1])
    assert collate.seetrek is not seetrek and collate.seetrek.config.detector_threads == 1
    assert collate.seetrek.detector.threads == 1 and collate.seetrek.config.keyframes == 4


def test_cache_is_hit_on_the_second_pass(seetrek, short_videos, tmp_path, monkeypatch):
    collate = SeeTrekCollator(seetrek, cache_dir=tmp_path / "cache")
    first = collate(_items(short_videos[:1]))
    assert (collate.cache.hits, collate.cache.misses) == (1, 1)  # the second question reuses the analysis
    monkeypatch.setattr(seetrek, "analyze", lambda video: pytest.fail("the analysis should come from the cache"))
    second = SeeTrekCollator(seetrek, cache_dir=tmp_path / "cache")(_items(short_videos[:1]))
    assert [r.prompt for r in first] == [r.prompt for r in second]
    assert torch.equal(first[0].keyframes, second[0].keyframes)
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [AnalysisCache(tmp_path / "cache").path(
        short_videos[0], seetrek.config).name]  # one entry, no temporary files left behind


def test_cache_key_follows_content_and_analysis_settings(seetrek, short_videos, tmp_path):
    cache = AnalysisCache(tmp_path)
    copy = tmp_path / "renamed.mp4"
    shutil.copy(short_videos[0], copy)
    assert content_hash(copy) == content_hash(short_videos[0]) != content_hash(short_videos[1])
    assert cache.path(copy, seetrek.config) == cache.path(short_videos[0], seetrek.config)
    assert cache.path(copy, seetrek.config) == cache.path(copy, seetrek.config.replace(keyframes=2, preset="qwen2_vl"))
    assert cache.path(copy, seetrek.config) != cache.path(copy, seetrek.config.replace(interval=2))
    assert cache.path(copy, seetrek.config) != cache.path(copy, seetrek.config.replace(detection_stride=2))
    frames = torch.zeros(4, 3, 8, 8, dtype=torch.uint8)
    assert content_hash(frames) == content_hash(frames.clone()) != content_hash(frames + 1)
    matrix = [[500.0, 0.0, 80.0], [0.0, 500.0, 60.0], [0.0, 0.0, 1.0]]  # numpy's calibration arrays key as lists
    keyed = {cache.path(copy, seetrek.config.replace(intrinsics=value))
             for value in (matrix, np.array(matrix), torch.tensor(matrix, dtype=torch.float64))}
    assert len(keyed) == 1
    four = [500.0, 500.0, 80.0, 60.0]
    assert cache.path(copy, seetrek.config.replace(intrinsics=[np.float64(v) for v in four])) == \
        cache.path(copy, seetrek.config.replace(intrinsics=four))


def test_unusable_cache_entries_are_recomputed_with_a_warning(seetrek, short_videos, analysis_cache_dir, tmp_path):
    source = AnalysisCache(analysis_cache_dir)
    analysis = source.load(short_videos[0], seetrek.config)
    if analysis is None:
        analysis = seetrek.analyze(short_videos[0])
    cache = AnalysisCache(tmp_path)
    path = cache.store(short_videos[0], seetrek.config, analysis)
    assert torch.equal(cache.load(short_videos[0], seetrek.config).positions, analysis.positions)
    entry = json.loads(path.read_text())
    for broken in ["{ not json", json.dumps({**entry, "key": {**entry["key"], "cache_version": 0}}),
                   json.dumps({**entry, "analysis": {**entry["analysis"], "version": 99}})]:
        path.write_text(broken)
        with pytest.warns(UserWarning, match="unusable and is recomputed"):
            assert cache.load(short_videos[0], seetrek.config) is None
    with pytest.warns(UserWarning, match="unusable"):
        result = encode_cached(seetrek, short_videos[0], "q", cache=cache)
    assert torch.equal(result.analysis.positions, analysis.positions)
    assert cache.load(short_videos[0], seetrek.config) is not None  # rewritten


def _decode_all(path):
    import av

    with av.open(str(path)) as container:
        return sum(1 for frame in container.decode(video=0) if frame.to_ndarray(format="rgb24").size)


def test_forked_processes_decode_after_the_parent_did(short_videos):
    """PyAV's per-thread scaler is not inherited through fork, where its threads would be missing."""
    import multiprocessing

    import seetrek_torch.runtime.fork_safety  # noqa: F401

    assert _decode_all(short_videos[0]) == 48
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_decode_all, (short_videos[0],)).get(timeout=60) == 48
