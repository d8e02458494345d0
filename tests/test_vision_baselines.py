"""The image-level baselines anomalyclip and saa_plus: the not-run path without weights, and the whole
scoring path on tiny random CLIP / SAM models (no weights; these are code-path checks, not results)."""

from dataclasses import replace

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from fgbench.baselines import _vision as V
from fgbench.baselines.anomalyclip import AnomalyCLIP, labelled_images_from_mvtec
from fgbench.baselines.saa_plus import SAAPlus
from fgbench.data import Rollout
from fgbench.detector import get_detector
from fgbench.errors import FgbenchError
from fgbench.profile import Profile
from fgbench.protocols.detection import RolloutSets, evaluate

TINY_SAA = dict(sam_model="tiny", clip_model="tiny", device="cpu", points_per_side=4, pred_iou_thresh=0.0,
                stability_score_thresh=0.0, max_region_area=1.0)


def _frames(n, anomalous, rng):
    """84 x 84 frames: a flat random colour with noise; anomalous ones carry a bright 24 px square."""
    base = rng.integers(40, 120, size=(n, 1, 1, 3))
    x = np.clip(base + rng.normal(0, 8, size=(n, 84, 84, 3)), 0, 255).astype(np.uint8)
    if anomalous:
        for i in range(n):
            r, c = rng.integers(5, 55, size=2)
            x[i, r:r + 24, c:c + 24] = 250
    return x


def _rollout(frames, success=True):
    return Rollout(features=np.zeros((len(frames), 2), dtype=np.float32), success=success, frames=frames)


def _fake_clip_cache(root):
    """open_clip's Hugging Face cache layout for ViT-L-14-336 'openai' (an empty file: presence only)."""
    repo = root / "open_clip" / "models--timm--vit_large_patch14_clip_336.openai"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0123abcd")
    (repo / "snapshots" / "0123abcd").mkdir(parents=True)
    path = repo / "snapshots" / "0123abcd" / "open_clip_model.safetensors"
    path.write_bytes(b"")
    return path


# -- registry and the not-run path -----------------------------------------------------------------
def test_both_detectors_are_registered_image_detectors_needing_weights():
    for name, cls in (("anomalyclip", AnomalyCLIP), ("saa_plus", SAAPlus)):
        assert get_detector(name) is cls
        assert cls.consumes == "images" and cls.needs_pretrained_weights
        assert isinstance(cls.NOTE, str) and cls.NOTE
    assert "Grounding DINO" in SAAPlus.NOTE and "CLIP" in SAAPlus.NOTE


def test_unavailable_reason_names_the_missing_files_and_how_to_get_them(tmp_path):
    reason = AnomalyCLIP.unavailable_reason(weights_dir=str(tmp_path))
    assert "weights missing: CLIP ViT-L-14-336 'openai' not found in " + str(tmp_path / "open_clip") in reason
    assert "create_model_and_transforms('ViT-L-14-336', pretrained='openai', cache_dir=" in reason
    assert "FGBENCH_WEIGHTS" in reason
    assert "learned prompts missing: " + str(tmp_path / "anomalyclip" / "prompts-ViT-L-14-336-openai.pt") in reason

    reason = SAAPlus.unavailable_reason(weights_dir=str(tmp_path))
    assert "sam_vit_h_4b8939.pth not found at " + str(tmp_path / "sam" / "sam_vit_h_4b8939.pth") in reason
    assert "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth" in reason
    assert "CLIP ViT-L-14-336 'openai' not found" in reason
    assert "sam_vit_b_01ec64.pth" in SAAPlus.unavailable_reason(weights_dir=str(tmp_path), sam_model="vit_b")


def test_weights_dir_defaults_to_the_environment_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_WEIGHTS", str(tmp_path / "from_env"))
    assert V.weights_root(None) == tmp_path / "from_env"
    assert str(tmp_path / "from_env" / "sam") in SAAPlus.unavailable_reason()


def test_unavailable_reason_is_none_when_files_are_present_and_builds_nothing(tmp_path, monkeypatch):
    def no_build(*args, **kwargs):
        raise AssertionError("unavailable_reason must not build a model")

    monkeypatch.setattr(V, "build_clip", no_build)
    monkeypatch.setattr(V, "build_sam", no_build)
    cached = _fake_clip_cache(tmp_path)
    assert V.find_clip_checkpoint("ViT-L-14-336", "openai", tmp_path) == cached
    prompts = tmp_path / "anomalyclip" / "prompts-ViT-L-14-336-openai.pt"
    prompts.parent.mkdir()
    prompts.write_bytes(b"")
    (tmp_path / "sam").mkdir()
    (tmp_path / "sam" / "sam_vit_h_4b8939.pth").write_bytes(b"")
    assert AnomalyCLIP.unavailable_reason(weights_dir=str(tmp_path)) is None
    assert SAAPlus.unavailable_reason(weights_dir=str(tmp_path)) is None
    assert AnomalyCLIP.unavailable_reason(clip_model="tiny", prompts="handcrafted") is None
    assert SAAPlus.unavailable_reason(sam_model="tiny", clip_model="tiny") is None


def test_the_protocol_writes_a_not_run_row_with_the_reason(tmp_path):
    profile = Profile(name="t", description="", low_dim_tasks=("lift",),
                      detector_config={"saa_plus": {"weights_dir": str(tmp_path)}})
    sets = RolloutSets(train=[], calib=[], test=[], files={})
    rows = evaluate("saa_plus", 0, sets, profile, "lift", "image")
    assert len(rows) == 1 and rows[0]["metric"] == "not_run" and np.isnan(rows[0]["value"])
    assert "sam_vit_h_4b8939.pth" in rows[0]["reason"]


def test_bad_config_and_bad_weight_files_give_clear_errors(tmp_path):
    with pytest.raises(FgbenchError, match="unknown SAM model type 'vit_x'.*vit_h"):
        SAAPlus(sam_model="vit_x")
    with pytest.raises(FgbenchError, match="unknown SAM model type"):
        SAAPlus.unavailable_reason(sam_model="vit_x")
    with pytest.raises(FgbenchError, match="unknown CLIP model 'ViT-Q'"):
        AnomalyCLIP.unavailable_reason(clip_model="ViT-Q")
    with pytest.raises(FgbenchError, match="no pretrained tag 'nope'"):
        AnomalyCLIP.unavailable_reason(clip_pretrained="nope")
    with pytest.raises(FgbenchError, match="unknown config keys \\['colour'\\]"):
        AnomalyCLIP(colour="red")
    with pytest.raises(FgbenchError, match="prompts 'magic' unknown"):
        AnomalyCLIP(prompts="magic")
    # an HTML error page saved as the SAM checkpoint, a truncated CLIP safetensors file
    (tmp_path / "sam").mkdir()
    (tmp_path / "sam" / "sam_vit_b_01ec64.pth").write_bytes(b"<html>404 Not Found</html>")
    saa = SAAPlus(weights_dir=str(tmp_path), sam_model="vit_b", device="cpu")
    with pytest.raises(FgbenchError, match="sam_vit_b_01ec64.pth is not a PyTorch checkpoint.*curl -L"):
        saa.fit([])
    _fake_clip_cache(tmp_path).write_bytes(b"\x00truncated")
    clip = AnomalyCLIP(weights_dir=str(tmp_path), prompts="handcrafted", device="cpu")
    with pytest.raises(FgbenchError, match="not a readable safetensors file.*create_model_and_transforms"):
        clip.fit([])


# -- anomalyclip on a tiny random CLIP ------------------------------------------------------------
@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A tiny AnomalyCLIP whose prompts were learned on plain frames vs frames with a bright square."""
    rng = np.random.default_rng(0)
    images = np.concatenate([_frames(24, False, rng), _frames(24, True, rng)])
    labels = np.r_[np.zeros(24), np.ones(24)]
    path = tmp_path_factory.mktemp("prompts") / "tiny.pt"
    det = AnomalyCLIP(seed=0, clip_model="tiny", device="cpu")
    history = det.learn_prompts(images, labels, epochs=20, lr=1e-2, batch_size=16, save_to=path, trained_on="synthetic")
    return det, history, path, rng


def test_learn_prompts_reduces_the_loss_and_ranks_held_out_anomalies_higher(learned):
    det, history, _, rng = learned
    assert history["loss_after"] < 0.8 * history["loss_before"]
    det.fit([])
    held_out = np.concatenate([_frames(16, False, rng), _frames(16, True, rng)])
    scores = det.score_images(held_out)
    assert np.all((scores >= 0) & (scores <= 1))
    assert roc_auc_score(np.r_[np.zeros(16), np.ones(16)], scores) > 0.8


def test_saved_prompts_load_into_a_new_detector_and_score_identically(learned):
    det, _, path, rng = learned
    again = AnomalyCLIP(seed=0, clip_model="tiny", device="cpu", prompts_path=str(path))
    assert AnomalyCLIP.unavailable_reason(clip_model="tiny", prompts_path=str(path)) is None
    again.fit([])
    frames = _frames(4, True, rng)
    np.testing.assert_allclose(again.score_images(frames), det.score_images(frames), atol=1e-6)
    assert again.describe()["prompts_source"] == str(path)
    other = AnomalyCLIP(clip_model="tiny", device="cpu", clip_pretrained="laion", prompts_path=str(path))
    with pytest.raises(FgbenchError, match="learned for CLIP tiny 'openai'"):
        other.fit([])


def test_anomalyclip_fit_step_score_streaming_equals_batch(learned, tmp_path):
    det, _, _, rng = learned
    rollout = _rollout(np.concatenate([_frames(3, False, rng), _frames(3, True, rng)]))
    det.fit([rollout])
    batch = det.score(rollout)
    det.reset()
    stream = np.array([det.step(f) for f in rollout.frames_iter()])
    assert batch.shape == (6,) and np.all(np.isfinite(batch))
    np.testing.assert_allclose(batch, stream, atol=1e-6)
    strided = AnomalyCLIP(seed=0, clip_model="tiny", device="cpu", stride=4, prompts_path=str(learned[2]))
    strided.fit([])
    s_batch = strided.score(rollout)
    strided.reset()
    s_stream = np.array([strided.step(f) for f in rollout.frames_iter()])
    np.testing.assert_allclose(s_batch, s_stream, atol=1e-6)
    np.testing.assert_allclose(s_batch, batch[[0, 0, 0, 0, 4, 4]], atol=1e-6)


def test_learned_prompts_are_required_unless_handcrafted_is_chosen(tmp_path):
    missing = AnomalyCLIP(clip_model="tiny", device="cpu", weights_dir=str(tmp_path))
    with pytest.raises(FgbenchError, match="prompts file .* does not exist"):
        missing.fit([])
    plain = AnomalyCLIP(clip_model="tiny", device="cpu", prompts="handcrafted")
    plain.fit([])
    scores = plain.score(_rollout(_frames(2, True, np.random.default_rng(1))))
    assert np.all(np.isfinite(scores))
    assert "ablation" in plain.describe()["prompts_source"] and plain.describe()["tiny_test_model"]


def test_mvtec_layout_loader(tmp_path):
    from PIL import Image

    for kind in ("good", "scratch"):
        folder = tmp_path / "bottle" / "test" / kind
        folder.mkdir(parents=True)
        for i in range(2):
            Image.fromarray(np.full((20, 30, 3), 40 * i, dtype=np.uint8)).save(folder / f"{i:03d}.png")
    images, labels = labelled_images_from_mvtec(tmp_path, size=16)
    assert images.shape == (4, 16, 16, 3) and images.dtype == np.uint8
    assert labels.tolist() == [0, 0, 1, 1]
    with pytest.raises(FgbenchError, match="no MVTec AD categories"):
        labelled_images_from_mvtec(tmp_path / "bottle", size=16)


# -- saa_plus on tiny random SAM and CLIP ---------------------------------------------------------
@pytest.fixture(scope="module")
def saa():
    det = SAAPlus(seed=0, **TINY_SAA)
    det.fit([])
    return det


def test_saa_plus_fit_step_score_streaming_equals_batch(saa):
    rng = np.random.default_rng(2)
    rollout = _rollout(np.concatenate([_frames(2, False, rng), _frames(2, True, rng)]))
    batch = saa.score(rollout)
    saa.reset()
    stream = np.array([saa.step(f) for f in rollout.frames_iter()])
    assert batch.shape == (4,) and np.all(np.isfinite(batch))
    np.testing.assert_array_equal(batch, stream)
    anomaly = saa.anomaly_map(rollout.frames[3])
    assert anomaly.shape == (84, 84) and saa.last_saliency.shape == (84, 84)
    assert saa.score_image(rollout.frames[3]) == anomaly.max() == batch[3]
    assert saa.last_regions and batch[3] > 0  # the tiny SAM proposes regions and CLIP scores them


def test_saa_plus_hybrid_prompts_filter_rescore_and_fuse_regions(saa, monkeypatch):
    """Injected proposals: the property prompt drops a too-large box, the confidence prompt keeps the
    k best, and the map is the score-weighted average sum(mask * score) / (1 + sum(mask))."""
    H = W = 84
    frame = _frames(1, False, np.random.default_rng(3))[0]

    def region(x, y, w, h):
        mask = np.zeros((H, W), dtype=bool)
        mask[y:y + h, x:x + w] = True
        return {"segmentation": mask, "bbox": [x, y, w, h], "area": int(mask.sum())}

    proposals = [region(5, 5, 10, 10), region(50, 50, 12, 12), region(0, 0, 70, 70)]  # the last: 69% of the frame
    real_generate = saa.generator.generate

    def generate(image):
        real_generate(image)  # runs SAM's encoder, whose embedding the saliency prompt reads
        return proposals

    monkeypatch.setattr(saa.generator, "generate", generate)
    monkeypatch.setattr(saa, "cfg", replace(saa.cfg, max_region_area=0.5, filter_object_like=False, k_mask=5))
    anomaly = saa.anomaly_map(frame)
    kept = saa.last_regions
    assert sorted(tuple(r["bbox"]) for r in kept) == [(5, 5, 10, 10), (50, 50, 12, 12)]
    for r in kept:
        assert r["score"] == pytest.approx(r["confidence"] * np.exp(3.0 * r["saliency"]))
        np.testing.assert_allclose(anomaly[r["mask"]], r["score"] / 2)
    assert np.all(anomaly[~(kept[0]["mask"] | kept[1]["mask"])] == 0)
    assert saa.score_image(frame) == anomaly.max() == max(r["score"] for r in kept) / 2

    monkeypatch.setattr(saa, "cfg", replace(saa.cfg, k_mask=1))
    saa.anomaly_map(frame)
    assert len(saa.last_regions) == 1 and saa.last_regions[0]["score"] == max(r["score"] for r in kept)


def test_saa_plus_needs_frames(saa):
    with pytest.raises(FgbenchError, match="has no frames"):
        saa.score(Rollout(features=np.zeros((3, 2)), success=True))
