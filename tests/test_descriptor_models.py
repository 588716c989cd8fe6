import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from services.common.errors import ModelWeightsError
from services.common.images import read_image_file
from services.descriptor.backbones import EfficientNetLite0, ResNet, torchvision_to_trunk_keys
from services.descriptor.extractor import PCA, DescriptorExtractor
from services.descriptor.models import CosPlaceNet, build_model
from services.descriptor.preprocessing import MAX_ASPECT, Preprocess


@pytest.fixture(scope="module")
def cosplace_r18_state():
    torch.manual_seed(0)
    return CosPlaceNet("resnet18", 512).state_dict()


def test_cosplace_key_layout_matches_the_released_checkpoints(cosplace_r18_state):
    keys = set(cosplace_r18_state)
    assert {
        "backbone.0.weight",
        "backbone.1.running_mean",
        "backbone.4.0.conv1.weight",
        "backbone.7.1.bn2.bias",
        "aggregation.1.p",
        "aggregation.3.weight",
        "aggregation.3.bias",
    } <= keys
    assert cosplace_r18_state["aggregation.3.weight"].shape == (512, 512)
    assert cosplace_r18_state["aggregation.1.p"].shape == (1,)


@pytest.mark.parametrize("wrap", ["bare", "model_state_dict", "module_prefix"])
def test_cosplace_loads_each_checkpoint_format(tmp_path, cosplace_r18_state, wrap):
    state = cosplace_r18_state
    if wrap == "model_state_dict":
        state = {"model_state_dict": state, "epoch": 3}
    elif wrap == "module_prefix":
        state = {"module." + k: v for k, v in state.items()}
    path = tmp_path / "ResNet18_512_cosplace.pth"
    torch.save(state, path)
    model, config = build_model("cosplace", weights=str(path), backbone="resnet18", dim=512)
    assert config == {"backbone": "resnet18", "dim": 512}
    assert torch.equal(model.aggregation[3].weight, cosplace_r18_state["aggregation.3.weight"])
    with torch.inference_mode():
        out = model(torch.randn(2, 3, 128, 160))
    assert out.shape == (2, 512)
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)


def test_wrong_keys_are_named(tmp_path, cosplace_r18_state):
    state = dict(cosplace_r18_state)
    state.pop("aggregation.3.bias")
    state["aggregation.9.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(
        ModelWeightsError, match=r"missing keys: aggregation\.3\.bias; unexpected keys: aggregation\.9\.weight"
    ):
        build_model("cosplace", weights=str(path), backbone="resnet18", dim=512)


def test_wrong_architecture_is_named_by_shape(tmp_path, cosplace_r18_state):
    path = tmp_path / "r18.pth"
    torch.save(cosplace_r18_state, path)
    with pytest.raises(
        ModelWeightsError, match=r"wrong shapes: aggregation\.3\.weight \(512, 512\) != \(2048, 2048\)|missing keys"
    ):
        build_model("cosplace", weights=str(path), backbone="resnet50", dim=2048)


def test_cosplace_without_weights_says_what_is_missing():
    with pytest.raises(ModelWeightsError, match="needs its weights.*--model-weights"):
        build_model("cosplace", backbone="resnet18", dim=512)


def test_torchvision_resnet_names_map_onto_the_trunk():
    trunk = ResNet("resnet18")
    tv = {}
    for key, value in trunk.state_dict().items():
        index, rest = key.split(".", 1)
        name = {"0": "conv1", "1": "bn1", "4": "layer1", "5": "layer2", "6": "layer3", "7": "layer4"}[index]
        tv[f"{name}.{rest}"] = value
    tv["fc.weight"] = torch.zeros(1000, 512)
    assert set(torchvision_to_trunk_keys(tv)) == set(trunk.state_dict())


def test_effnet_lite0_shipped_weights_give_imagenet_predictions(shared_data):
    """The wheel's weights are really ImageNet weights: the full network (with its classifier)
    is confident on a real photo, and the trunk's features are not random."""
    from efficientnet_lite_pytorch import EfficientNet

    from services.common.images import read_image_file
    from services.descriptor.backbones import efficientnet_lite0_weights_path

    net = EfficientNet.from_name("efficientnet-lite0", image_size=None)
    net.load_state_dict(torch.load(efficientnet_lite0_weights_path(), weights_only=True))
    x = Preprocess("center_crop", 224)(read_image_file(shared_data / "pairs" / "sacre_coeur1.jpg"))[None]
    with torch.inference_mode():
        probs = net.eval()(x).softmax(1)
    assert probs.max() > 0.2  # a random net gives ~0.001 per class


def test_default_model_gives_unit_descriptors_and_levels_are_lazy():
    model, config = build_model("effnet-lite0-gem")
    assert config == {"level": "head", "p": 3.0} and model.dim == 1280
    out = EfficientNetLite0(pretrained=False).forward_levels(torch.randn(1, 3, 64, 64), ["s8"])
    assert list(out) == ["s8"] and out["s8"].shape == (1, 40, 8, 8)


def test_extractor_batches_mixed_sizes_and_matches_single_images():
    model, _ = build_model("effnet-lite0-gem")
    rng = np.random.default_rng(0)
    images = [(rng.random((h, w, 3)) * 255).astype(np.uint8) for h, w in [(120, 160), (200, 100), (120, 160)]]
    extractor = DescriptorExtractor(model, Preprocess("shorter_side", 96), batch_size=2)
    batched = extractor.extract_many(images)
    single = np.stack([extractor.extract(im) for im in images])
    assert batched.shape == (3, 1280)
    assert np.allclose(batched, single, atol=1e-4)
    assert np.allclose(np.linalg.norm(batched, axis=1), 1.0, atol=1e-5)


def test_pca_whitening_reduces_and_normalises():
    x = np.random.default_rng(1).normal(size=(300, 64)).astype(np.float32)
    for whiten in (False, True):
        pca = PCA.fit(x, 16, whiten)
        y = pca(x)
        assert y.shape == (300, 16) and np.allclose(np.linalg.norm(y, axis=1), 1, atol=1e-5)


@pytest.mark.parametrize(
    "mode,shape",
    [("shorter_side", (96, 128)), ("hard_resize", (96, 96)), ("center_crop", (96, 96)), ("none", (120, 160))],
)
def test_preprocessing_modes(mode, shape):
    tensor = Preprocess(mode, 96)(np.zeros((120, 160, 3), np.uint8))
    assert tuple(tensor.shape) == (3, *shape)


def test_normalisation_gives_the_bits_of_the_imagenet_formula(shared_data):
    """The per-value lookup must equal normalising the resized image with the formula, bit for
    bit: the maps' stored descriptors were extracted with the formula."""
    rgb = read_image_file(shared_data / "pairs" / "sacre_coeur1.jpg")
    preprocess = Preprocess("shorter_side", 97)
    resized = preprocess.resize(rgb).astype(np.float32) / 255.0
    mean, std = np.float32([0.485, 0.456, 0.406]), np.float32([0.229, 0.224, 0.225])
    formula = ((resized - mean) / std).transpose(2, 0, 1)
    assert np.array_equal(preprocess(rgb).numpy(), formula)
    with pytest.raises(TypeError, match="uint8"):
        preprocess(rgb.astype(np.float32))


@given(
    height=st.integers(16, 20_000),
    width=st.integers(16, 20_000),
    size=st.sampled_from([32, 224, 512]),
    mode=st.sampled_from(["shorter_side", "none", "center_crop", "hard_resize"]),
)
def test_preprocessing_output_is_bounded_whatever_the_shape(height, width, size, mode):
    """The pixels after the resize are bounded before they are allocated (a 16 x 100,000 strip
    at shorter side 512 would otherwise be 1.6 G pixels)."""
    preprocess = Preprocess(mode, size)
    h, w = preprocess.output_shape(height, width)
    limit = max(MAX_ASPECT * size * size, preprocess.max_side**2)
    assert 1 <= h * w <= limit
    if mode == "shorter_side" and max(height, width) <= MAX_ASPECT * min(height, width):
        assert min(h, w) == size  # ordinary photos keep the exact shorter side


def test_center_crop_crops_before_resizing():
    strip = np.zeros((16, 4000, 3), np.uint8)
    strip[:, 1992:2008] = 255  # the central 16x16 square is white
    out = Preprocess("center_crop", 64).resize(strip)
    assert out.shape == (64, 64, 3) and out.min() == 255
