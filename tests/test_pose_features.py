"""Dense feature pyramids: levels, normalisation, laziness, and ResNet-18 checkpoint layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common.errors import InvalidOption, ModelWeightsError
from services.descriptor.backbones import ResNet
from services.pose import mcloc
from services.pose.features import DenseFeatures, feature_distance, load_resnet18

TRUNK_TO_TORCHVISION = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}


@pytest.fixture(scope="module")
def lite0():
    return DenseFeatures("efficientnet_lite0")


def random_images(count=2, height=96, width=128, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (count, height, width, 3), dtype=np.uint8)


def test_lite0_levels_have_the_documented_strides_and_unit_norm(lite0):
    images = random_images()
    maps = lite0(images, ["s4", "s8", "s16", "s32"])
    for level, (channels, stride) in lite0.levels.items():
        assert maps[level].shape == (2, channels, 96 // stride, 128 // stride)
        assert torch.allclose(maps[level].norm(dim=1), torch.ones(()), atol=1e-4)


def test_score_is_zero_for_identical_images_and_grows_with_difference(lite0):
    images = random_images(3)
    images[1] = np.clip(images[0].astype(int) + 20, 0, 255)  # a mild brightness change of image 0
    features = lite0(images, "s8")["s8"]
    scores = feature_distance(features[0], features).numpy()
    assert scores[0] < 1e-3
    assert scores[0] < scores[1] < scores[2] <= 2.0


def test_only_the_layers_a_level_needs_run():
    # the torch reference runs the module itself, so a hook sees every block it runs; the
    # OpenVINO graphs are traced from the same forward_levels (and so are as short)
    reference = DenseFeatures("efficientnet_lite0", runtime="torch")
    called = []
    hook = reference.model._blocks[10].register_forward_hook(lambda *args: called.append(True))
    try:
        reference(random_images(1), "s8")
        assert not called
        reference(random_images(1), "s16")
        assert called
    finally:
        hook.remove()


def test_openvino_features_and_scores_agree_with_the_torch_reference(lite0):
    assert lite0.runtime == "openvino"
    reference = DenseFeatures("efficientnet_lite0", runtime="torch")
    images = random_images(5, seed=3)
    images[1] = np.clip(images[0].astype(int) + 20, 0, 255)
    # one compiled graph serves every batch size, split over the streams (5 -> 3 + 2 on 2 cores)
    for batch in (images[:1], images[:2], images):
        fast = lite0(batch, ["s8", "s16"])
        slow = reference(batch, ["s8", "s16"])
        for level in ("s8", "s16"):
            assert fast[level].shape == slow[level].shape
            # per pixel, the unit feature vectors point the same way
            cosine = (fast[level] * slow[level]).sum(dim=1)
            assert cosine.min() > 0.999, (level, float(cosine.min()))
    fast_scores = feature_distance(fast["s8"][0], fast["s8"]).numpy()
    slow_scores = feature_distance(slow["s8"][0], slow["s8"]).numpy()
    assert np.abs(fast_scores - slow_scores).max() < 1e-3
    assert list(np.argsort(fast_scores)) == list(np.argsort(slow_scores))


def test_unknown_runtime_is_rejected():
    with pytest.raises(InvalidOption, match="openvino"):
        DenseFeatures("efficientnet_lite0", runtime="tensorrt")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_a_cuda_device_is_refused_not_replaced_by_the_cpu():
    with pytest.raises(RuntimeError, match="no CUDA device"):
        DenseFeatures("efficientnet_lite0", runtime="torch", device="cuda")
    with pytest.raises(ValueError, match="VLOC_RUNTIME=torch"):  # OpenVINO runs on the CPU only
        DenseFeatures("efficientnet_lite0", runtime="openvino", device="cuda:0")


def test_refine_takes_the_runtime_and_device_from_the_settings(monkeypatch):
    monkeypatch.setattr(mcloc, "_extractors", {})
    monkeypatch.setenv("VLOC_RUNTIME", "torch")
    monkeypatch.setenv("VLOC_DEVICE", "cpu")
    extractor = mcloc.feature_extractor("efficientnet_lite0")
    assert (extractor.runtime, extractor.device.type) == ("torch", "cpu")
    assert next(extractor.model.parameters()).device.type == "cpu"
    monkeypatch.setenv("VLOC_RUNTIME", "openvino")
    monkeypatch.setenv("VLOC_DEVICE", "cuda")
    with pytest.raises(ValueError, match="MCLoc's dense features"):
        mcloc.feature_extractor("efficientnet_lite0")


def test_unknown_levels_and_backbones_are_rejected(lite0):
    with pytest.raises(InvalidOption, match="s4"):
        lite0(random_images(1), "layer3")
    with pytest.raises(InvalidOption, match="resnet18"):
        DenseFeatures("vgg16")


def reference_resnet18(seed=0) -> ResNet:
    torch.manual_seed(seed)
    model = ResNet("resnet18", last_layer=4)
    for module in model.modules():  # random but non-trivial batch-norm statistics
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.1, 0.1)
            module.running_var.uniform_(0.5, 1.5)
    return model.eval()


def torchvision_layout(model: ResNet) -> dict[str, torch.Tensor]:
    state = {}
    for key, value in model.state_dict().items():
        index, rest = key.split(".", 1)
        state[f"{TRUNK_TO_TORCHVISION[index]}.{rest}"] = value
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    return state


@pytest.mark.parametrize("layout", ["torchvision", "cosplace", "cosplace_dataparallel_wrapped"])
def test_resnet18_loads_torchvision_and_cosplace_layouts(tmp_path, layout):
    model = reference_resnet18()
    if layout == "torchvision":
        state = torchvision_layout(model)
    else:
        state = {f"backbone.{k}": v for k, v in model.state_dict().items()}
        state["aggregation.1.p"] = torch.ones(1) * 3
        state["aggregation.3.weight"], state["aggregation.3.bias"] = torch.zeros(512, 512), torch.zeros(512)
        if layout == "cosplace_dataparallel_wrapped":
            state = {"model_state_dict": {f"module.{k}": v for k, v in state.items()}}
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    features = DenseFeatures("resnet18", weights_path=path, runtime="torch")
    images = random_images(1, 64, 64)
    x = (
        torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
        - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    ) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.inference_mode():
        expected = torch.nn.functional.normalize(model.forward_levels(x, ["layer3"])["layer3"], dim=1)
    got = features(images, "layer3")["layer3"]
    assert got.shape == (1, 256, 4, 4)
    assert torch.allclose(got, expected, atol=1e-4)


def test_resnet18_checkpoint_problems_are_named(tmp_path):
    with pytest.raises(ModelWeightsError, match="efficientnet_lite0"):
        load_resnet18(None)
    with pytest.raises(ModelWeightsError, match="does not exist"):
        load_resnet18(tmp_path / "absent.pth")
    state = torchvision_layout(reference_resnet18())
    del state["layer2.0.conv1.weight"]
    torch.save(state, tmp_path / "broken.pth")
    with pytest.raises(ModelWeightsError, match="5.0.conv1.weight"):
        load_resnet18(tmp_path / "broken.pth")


# ------------------------------------------------------------------------------ int8 features


def landmark_photos(shared_data, count=8) -> list[np.ndarray]:
    from services.common.images import read_image_file

    paths = sorted((shared_data / "landmarks" / "database").glob("*.jpg"))[:count]
    return [read_image_file(path) for path in paths]


def test_int8_features_agree_with_f32_on_real_photos_they_were_not_calibrated_on(lite0, shared_data):
    """int8 graphs are calibrated on renders of a generated town (services/pose/int8.py); on
    real photos their unit feature vectors still point within a few degrees of f32's
    (measured 0.974 mean cosine at 96x72), and MCLoc scores rank photos nearly as f32 does
    (Spearman 0.88-1.0 measured)."""
    import cv2

    photos = np.stack([cv2.resize(p, (96, 72), interpolation=cv2.INTER_AREA) for p in landmark_photos(shared_data)])
    f32 = lite0(photos, "s16")["s16"]
    int8 = lite0(photos, "s16", precision="int8")["s16"]
    cosine = (f32 * int8).sum(dim=1)
    assert float(cosine.mean()) > 0.95 and float(cosine.median()) > 0.96, float(cosine.mean())
    for query in range(len(photos)):
        f32_order = np.argsort(feature_distance(f32[query], f32).numpy())
        int8_order = np.argsort(feature_distance(int8[query], int8).numpy())
        assert f32_order[0] == int8_order[0] == query
        # the other photos in nearly the same order (Spearman's rho from ranks: no ties here)
        f32_rank, int8_rank = np.argsort(f32_order), np.argsort(int8_order)
        rho = 1 - 6 * ((f32_rank - int8_rank) ** 2).sum() / (len(photos) * (len(photos) ** 2 - 1))
        assert rho > 0.8, (query, rho)


def test_feature_precision_is_checked_and_the_torch_reference_stays_f32(lite0, caplog):
    with pytest.raises(InvalidOption, match="int8"):
        lite0(random_images(1), "s16", precision="int4")
    reference = DenseFeatures("efficientnet_lite0", runtime="torch")
    images = random_images(2)
    with caplog.at_level("WARNING", logger="vloc.pose"):
        int8 = reference(images, "s16", precision="int8")["s16"]
    assert "torch runtime computes them in f32" in caplog.text
    assert torch.equal(int8, reference(images, "s16")["s16"])


# ------------------------------------------------------------------------------ bf16 features


def _cpu_computes_bf16() -> bool:
    import openvino as ov

    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


@pytest.mark.skipif(not _cpu_computes_bf16(), reason="this CPU has no native bf16 (AVX512_BF16 or AMX)")
def test_bf16_features_are_compiled_in_bf16_and_agree_with_f32_on_real_photos(lite0, shared_data):
    """bf16 is asked for by name (every other graph is pinned to f32): its graph says bf16, and
    on real photos its unit vectors point where f32's do (bf16 keeps 8 bits of mantissa)."""
    import cv2

    photos = np.stack([cv2.resize(p, (128, 96), interpolation=cv2.INTER_AREA) for p in landmark_photos(shared_data)])
    f32 = lite0(photos, "s8")["s8"]
    bf16 = lite0(photos, "s8", precision="bf16")["s8"]
    compiled = {key[3]: graph for key, graph in lite0._openvino._compiled.items() if key[1:3] == (96, 128)}
    assert str(compiled["bf16"].get_property("INFERENCE_PRECISION_HINT")) == "<Type: 'bfloat16'>"
    assert str(compiled["f32"].get_property("INFERENCE_PRECISION_HINT")) == "<Type: 'float32'>"
    cosine = (f32 * bf16).sum(dim=1)
    assert float(cosine.mean()) > 0.99, float(cosine.mean())
    assert not torch.equal(f32, bf16)  # another computation, not f32 under another name
    for query in range(len(photos)):  # each photo still scores itself best
        assert int(np.argmin(feature_distance(bf16[query], f32).numpy())) == query


def test_bf16_features_are_refused_on_a_cpu_without_native_bf16(cpu_without_bf16):
    """Elsewhere OpenVINO would run f32 under the bf16 name: the schedule is refused, saying why."""
    features = DenseFeatures("efficientnet_lite0", runtime="openvino")
    with pytest.raises(InvalidOption, match="bf16 features need a CPU that computes bf16 natively"):
        features(random_images(1), "s8", precision="bf16")
    assert features(random_images(1), "s8")["s8"].shape == (1, 40, 12, 16)  # f32 is unaffected
