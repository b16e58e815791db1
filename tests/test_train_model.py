"""Model shapes, conv1 initialisation, pretrained-weight loading, freezing and per-group LRs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torchvision
from train_tables import TEST_SIZE

from slamperf.cli import main
from slamperf.errors import TrainingError
from slamperf.train import freezing, weights
from slamperf.train.config import Arch, Conv1Init, Formulation, OptimConfig, parse_train_config
from slamperf.train.model import BACKBONES, Group, build_model
from slamperf.train.optim import build_optimizer


@pytest.fixture(scope="module")
def alexnet_state(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """An ImageNet-layout AlexNet state dict with known random values, saved to a file."""
    torch.manual_seed(11)
    state = torchvision.models.alexnet(weights=None).state_dict()
    path = tmp_path_factory.mktemp("weights") / "alexnet-test.pth"
    torch.save(state, path)
    return path, state


@pytest.mark.parametrize("arch", list(Arch))
@pytest.mark.parametrize("formulation", list(Formulation))
def test_output_shapes_for_each_backbone(arch: Arch, formulation: Formulation) -> None:
    model = build_model(arch, 5, formulation, Conv1Init.RANDOM, None).eval()
    pair = torch.randint(0, 256, (3, 2, *TEST_SIZE), dtype=torch.uint8)
    out = model(pair)
    assert out.shape == (3, 2, 5 if formulation == Formulation.CLASSIFICATION else 1)
    # conv1 takes 6 channels, every parameter belongs to a group
    first = next(m for m in model.modules() if isinstance(m, torch.nn.Conv2d))
    assert first.in_channels == 6
    groups = {model.group_of(name) for name, _ in model.named_parameters()}
    assert Group.NEW in groups and Group.CONV5 in groups


def test_wide_input_sizes_work_without_retraining_the_layout() -> None:
    model = build_model(Arch.ALEXNET, 3, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None).eval()
    for size in ((128, 416), (96, 320), (224, 224)):
        assert model(torch.zeros(1, 2, *size)).shape == (1, 2, 3)


@pytest.mark.parametrize(
    ("arch", "layer"),
    [
        (Arch.ALEXNET, "features.0"),
        (Arch.RESNET18, "conv1"),
        (Arch.MOBILENET_V3_SMALL, "features.0.0"),
    ],
)
def test_a_torchvision_layout_without_the_expected_conv1_is_named(arch: Arch, layer: str) -> None:
    """A first layer that is not a Conv2d (another torchvision layout) is refused by name."""
    net = BACKBONES[arch].build()
    net.set_submodule(layer, torch.nn.Identity())
    with pytest.raises(
        TrainingError, match=rf"^{layer} of the torchvision model: Identity, expected Conv2d"
    ):
        BACKBONES[arch].adapt(net, False)


def test_pretrained_conv1_is_rgb_filters_on_both_images_halved(alexnet_state) -> None:
    path, state = alexnet_state
    loaded = weights.load_state(Arch.ALEXNET, path)
    model = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.PRETRAINED, loaded)
    conv1 = model.backbone.features[0]
    w = state["features.0.weight"]
    torch.testing.assert_close(conv1.weight[:, :3], w / 2)
    torch.testing.assert_close(conv1.weight[:, 3:], w / 2)
    torch.testing.assert_close(model.backbone.features[10].weight, state["features.10.weight"])
    torch.testing.assert_close(model.backbone.classifier[4].weight, state["classifier.4.weight"])
    # identical left/right images: the 6-channel conv1 answers as the RGB one does to one image
    x = torch.rand(1, 3, 40, 40)
    reference = torch.nn.functional.conv2d(x, w, state["features.0.bias"], stride=4, padding=2)
    torch.testing.assert_close(conv1(torch.cat([x, x], dim=1)), reference, atol=1e-5, rtol=1e-5)
    # random conv1 (the paper): the other pretrained layers load all the same
    random = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, loaded)
    assert not torch.allclose(random.backbone.features[0].weight[:, :3], w / 2)
    torch.testing.assert_close(random.backbone.classifier[1].weight, state["classifier.1.weight"])


def test_weights_from_the_hub_cache_honour_torch_home(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    expected = tmp_path / "torch" / "hub" / "checkpoints"
    path = weights.cache_path(Arch.RESNET18)
    assert path.parent == expected and path.name.startswith("resnet18-")
    with pytest.raises(TrainingError, match=r"slamperf weights fetch --arch resnet18"):
        weights.load_state(Arch.RESNET18, None)
    assert main(["weights", "path", "--arch", "resnet18"]) == 1
    torch.manual_seed(5)
    state = torchvision.models.resnet18(weights=None).state_dict()
    path.parent.mkdir(parents=True)
    torch.save(state, path)
    assert main(["weights", "path", "--arch", "resnet18"]) == 0
    loaded = weights.load_state(Arch.RESNET18, None)
    model = build_model(Arch.RESNET18, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, loaded)
    torch.testing.assert_close(
        model.backbone.layer4[0].conv1.weight, state["layer4.0.conv1.weight"]
    )


def test_wrong_or_missing_weights_are_clear_errors(tmp_path, alexnet_state) -> None:
    with pytest.raises(TrainingError, match=r"not found at .*nothing\.pth.*pretrained: false"):
        weights.load_state(Arch.ALEXNET, tmp_path / "nothing.pth")
    path, _ = alexnet_state
    with pytest.raises(TrainingError, match=r"do not fit torchvision's resnet18"):
        build_model(Arch.RESNET18, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM,
                    weights.load_state(Arch.RESNET18, path))  # fmt: skip
    garbage = tmp_path / "garbage.pth"
    garbage.write_text("not a tensor file")
    with pytest.raises(TrainingError, match=r"not a readable torch state dict"):
        weights.load_state(Arch.ALEXNET, garbage)


def test_freezing_schedules_by_name_and_gradual_stages() -> None:
    model = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)

    def trainable() -> set[str]:
        return {n.rsplit(".", 1)[0] for n, p in model.named_parameters() if p.requires_grad}

    freezing.apply(model, freezing.trainable_groups("new-only", 0))
    assert trainable() == {"backbone.features.0", "head_t", "head_r"}
    freezing.apply(model, freezing.trainable_groups("+fc-last", 0))
    assert trainable() == {"backbone.features.0", "head_t", "head_r", "backbone.classifier.4"}
    freezing.apply(model, freezing.trainable_groups("+fc-all", 0))
    assert "backbone.classifier.1" in trainable() and "backbone.features.10" not in trainable()
    freezing.apply(model, freezing.trainable_groups("+conv5", 0))
    assert "backbone.features.10" in trainable() and "backbone.features.8" not in trainable()
    stages = [freezing.stage_name("gradual", e, every=2) for e in range(10)]
    assert stages == ["new-only"] * 2 + ["+fc-last"] * 2 + ["+fc-all"] * 2 + ["+conv5"] * 4


def test_schedules_that_freeze_random_layers_are_named() -> None:
    """Without pretrained weights every group is random; a frozen one is reported."""
    G = Group
    assert freezing.random_frozen("+conv5", 1, 8, pretrained=False) == [G.CONV]
    assert freezing.random_frozen("new-only", 1, 8, pretrained=False) == [
        G.FC_LAST, G.FC_REST, G.CONV5, G.CONV]  # fmt: skip
    # gradual over 3 epochs reaches +fc-all: conv5 and conv stay frozen throughout, the fc
    # layers in the first epochs
    assert freezing.random_frozen("gradual", 1, 3, pretrained=False) == [
        G.FC_LAST, G.FC_REST, G.CONV5, G.CONV]  # fmt: skip
    assert freezing.random_frozen("all", 1, 8, pretrained=False) == []
    assert freezing.random_frozen("+conv5", 1, 8, pretrained=True) == []


def test_frozen_layers_do_not_move_and_lrs_follow_groups(tmp_path) -> None:
    cfg = parse_train_config({"table": "x.csv"}).optim  # defaults: the paper's final LRs
    assert dict(cfg.lrs) == {"new": 1e-3, "classifier": 1e-4, "conv5": 1e-5, "conv": 1e-5}
    torch.manual_seed(0)
    model = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    opt = build_optimizer(model, OptimConfig(**{**cfg.__dict__, "weight_decay": 0.0}))
    lrs = {g["name"]: g["lr"] for g in opt.param_groups}
    assert lrs == {"new": 1e-3, "fc_last": 1e-4, "fc_rest": 1e-4, "conv5": 1e-5, "conv": 1e-5}
    freezing.apply(model, freezing.trainable_groups("new-only", 0))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    out = model(torch.randint(0, 256, (2, 2, *TEST_SIZE)).float())
    out.sum().backward()
    opt.step()
    for name, param in model.named_parameters():
        moved = not torch.equal(param, before[name])
        assert moved == (model.group_of(name) == Group.NEW), name


@pytest.mark.parametrize("arch", ["alexnet"])
def test_too_small_an_input_is_refused_naming_the_key(arch: str) -> None:
    """torchvision's own AlexNet features fail below 63 pixels a side and work at 63 (the
    reference); the train config refuses 62 at plan time, naming the key, instead of a
    traceback in the first training step."""
    from torchvision.models import alexnet

    from slamperf.errors import ConfigError
    from slamperf.train.config import resolve_section

    features = alexnet(weights=None).features
    with torch.no_grad():
        assert features(torch.zeros(1, 3, 63, 63)).shape[-1] == 1
        with pytest.raises(RuntimeError):
            features(torch.zeros(1, 3, 62, 208))
    base = {"table": "t.parquet", "model": {"arch": arch, "input_size": [63, 63]}}
    resolve_section({"train": base})
    small = {**base, "model": {"arch": arch, "input_size": [62, 208]}}
    with pytest.raises(ConfigError, match=r"^train\.model\.input_size: \[62, 208\] is too small"):
        resolve_section({"train": small})
    lidar = {
        **base,
        "augment": {"brightness": 0.0, "contrast": 0.0},
        "model": {"arch": arch, "input": "lidar", "range_image": {"rows": 32, "cols": 512}},
    }
    with pytest.raises(ConfigError, match=r"^train\.model\.range_image: \[32, 512\] is too small"):
        resolve_section({"train": lidar})


def test_mobilenet_groups_cover_torchvision_layers_and_pretrained_weights_load(tmp_path) -> None:
    """MobileNetV3-Small against torchvision's own model: every parameter of the adapted
    net is one of torchvision's (conv1 reshaped, the 1000-way layer gone) and in a group;
    only the stem block is ``new``; a state dict of torchvision's layout loads into the
    other layers and (conv1_init pretrained) into conv1 as the RGB filters halved."""
    torch.manual_seed(3)
    reference = torchvision.models.mobilenet_v3_small(weights=None)
    state = reference.state_dict()
    path = tmp_path / "mobilenet-test.pth"
    torch.save(state, path)
    loaded = weights.load_state(Arch.MOBILENET_V3_SMALL, path)
    # `slamperf weights fetch --arch mobilenet_v3_small` fills torchvision's own file name,
    # checked against the SHA-256 prefix that name carries
    url = torchvision.models.MobileNet_V3_Small_Weights.DEFAULT.url
    assert weights.cache_path(Arch.MOBILENET_V3_SMALL).name == Path(url).name
    assert Path(url).stem.endswith(weights.expected_sha256(Path(url).name))
    model = build_model(
        Arch.MOBILENET_V3_SMALL, 5, Formulation.CLASSIFICATION, Conv1Init.PRETRAINED, loaded
    )
    ours = {n.removeprefix("backbone."): p for n, p in model.named_parameters()}
    theirs = dict(reference.named_parameters())
    assert set(ours) - {"head_t.weight", "head_t.bias", "head_r.weight", "head_r.bias"} == (
        set(theirs) - {"classifier.3.weight", "classifier.3.bias"}
    )
    groups = {n: model.group_of(f"backbone.{n}") for n in ours if not n.startswith("head_")}
    assert {n for n, g in groups.items() if g == Group.NEW} == {
        "features.0.0.weight", "features.0.1.weight", "features.0.1.bias"}  # fmt: skip
    assert set(groups.values()) == {Group.NEW, Group.CONV, Group.CONV5, Group.FC_LAST}
    assert (
        groups["features.12.0.weight"] == Group.CONV5
        and groups["features.1.block.0.0.weight"] == Group.CONV
    )
    w = state["features.0.0.weight"]
    torch.testing.assert_close(ours["features.0.0.weight"], torch.cat([w, w], dim=1) / 2)
    for name in ("features.5.block.1.0.weight", "features.12.1.bias", "classifier.0.weight"):
        torch.testing.assert_close(ours[name], state[name])
    # the network's output is torchvision's features of the normalised stereo input
    model.eval(), reference.eval()
    pair = torch.randint(0, 256, (2, 2, *TEST_SIZE)).float()
    with torch.no_grad():
        grey = (pair / 255.0).repeat_interleave(3, dim=1)
        mean = torch.tensor([0.485, 0.456, 0.406] * 2).view(1, 6, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225] * 2).view(1, 6, 1, 1)
        x = (grey - mean) / std
        rgb = (x[:, :3] + x[:, 3:]) / 2  # conv1 is linear: halved filters on both = one on the mean
        reference.classifier[3] = torch.nn.Identity()
        torch.testing.assert_close(model.features(pair), reference(rgb), atol=1e-4, rtol=1e-4)


def test_mobilenet_gradual_unfreezing_follows_its_groups() -> None:
    model = build_model(
        Arch.MOBILENET_V3_SMALL, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None
    )

    def trainable() -> set[str]:
        return {n for n, p in model.named_parameters() if p.requires_grad}

    freezing.apply(model, freezing.trainable_groups("new-only", 0))
    assert {n.split(".")[0] for n in trainable()} == {"backbone", "head_t", "head_r"}
    assert all(n.startswith(("backbone.features.0.", "head_")) for n in trainable())
    freezing.apply(model, freezing.trainable_groups("+fc-last", 0))
    assert "backbone.classifier.0.weight" in trainable()
    freezing.apply(model, freezing.trainable_groups("+conv5", 0))
    assert "backbone.features.9.block.0.0.weight" in trainable()
    assert "backbone.features.8.block.0.0.weight" not in trainable()
    freezing.apply(model, freezing.trainable_groups("all", 0))
    assert len(trainable()) == len(list(model.parameters()))


def test_mobilenet_takes_the_smallest_inputs_the_schema_allows() -> None:
    """torchvision's own MobileNetV3-Small pads every convolution, so it takes the schema's
    smallest sizes (a 32x32 stereo input, a 1x8 range image) where AlexNet's features fail
    (the reference); the train config accepts them for it and refuses them for AlexNet."""
    from torchvision.models import alexnet, mobilenet_v3_small

    from slamperf.errors import ConfigError
    from slamperf.train.config import resolve_section

    reference = mobilenet_v3_small(weights=None).eval()
    with torch.no_grad():
        for size in ((32, 32), (1, 8)):
            assert reference(torch.zeros(1, 3, *size)).shape == (1, 1000)
        with pytest.raises(RuntimeError):
            alexnet(weights=None).features(torch.zeros(1, 3, 1, 8))
    small = {"rows": 1, "cols": 8}
    lidar = {"table": "t.parquet", "augment": {"brightness": 0.0, "contrast": 0.0}}
    for arch in ("mobilenet_v3_small", "alexnet"):
        sections = [
            {"table": "t.parquet", "model": {"arch": arch, "input_size": [32, 32]}},
            {**lidar, "model": {"arch": arch, "input": "lidar", "range_image": small}},
        ]
        for section in sections:
            if arch == "alexnet":
                with pytest.raises(ConfigError, match=r"too small for alexnet"):
                    resolve_section({"train": section})
            else:
                assert resolve_section({"train": section})["model"]["arch"] == arch
