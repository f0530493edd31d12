"""Fast-SCNN structure (paper Table 1): parameter count, layer output shapes, exact PPM pooling."""

import pytest

torch = pytest.importorskip("torch")
import torch.nn.functional as F  # noqa: E402

from shared_schema.classes import NUM_CLASSES  # noqa: E402
from tools.train.fastscnn import ExactAdaptiveAvgPool2d, FastSCNN, count_parameters  # noqa: E402

torch.set_num_threads(1)


def test_parameter_count_about_1_1_million():
    n = count_parameters(FastSCNN())
    assert 1.0e6 <= n <= 1.25e6, f"Fast-SCNN has {n} parameters, expected about 1.1 M"


def test_layer_output_shapes_at_512x1024():
    net = FastSCNN().eval()
    ltd = net.learning_to_downsample
    gfe = net.global_features
    probes = {
        "conv2d_32_s2": ltd[0],
        "dsconv_48_s2": ltd[1],
        "dsconv_64_s2": ltd[2],
        "bottleneck_64_s2": gfe.stage1,
        "bottleneck_96_s2": gfe.stage2,
        "bottleneck_128_s1": gfe.stage3,
        "ppm": gfe.ppm,
        "ffm": net.fusion,
        "classifier": net.classifier,
    }
    shapes = {}
    hooks = [
        m.register_forward_hook(lambda _m, _i, o, k=k: shapes.__setitem__(k, tuple(o.shape)))
        for k, m in probes.items()
    ]
    with torch.no_grad():
        out = net(torch.randn(1, 3, 512, 1024))
    for h in hooks:
        h.remove()
    expected = {
        "conv2d_32_s2": (1, 32, 256, 512),  # 1/2
        "dsconv_48_s2": (1, 48, 128, 256),  # 1/4
        "dsconv_64_s2": (1, 64, 64, 128),  # 1/8
        "bottleneck_64_s2": (1, 64, 32, 64),  # 1/16
        "bottleneck_96_s2": (1, 96, 16, 32),  # 1/32
        "bottleneck_128_s1": (1, 128, 16, 32),  # 1/32
        "ppm": (1, 128, 16, 32),
        "ffm": (1, 128, 64, 128),  # 1/8
        "classifier": (1, NUM_CLASSES, 64, 128),
    }
    for k, want in expected.items():
        assert shapes[k] == want, f"{k}: output {shapes[k]}, expected {want}"
    assert tuple(out.shape) == (1, NUM_CLASSES, 512, 1024), f"final output {tuple(out.shape)}"


def test_bottleneck_residual_only_where_stride_1_and_same_channels():
    gfe = FastSCNN().global_features
    flags = [[b.use_residual for b in stage] for stage in (gfe.stage1, gfe.stage2, gfe.stage3)]
    # stage1: 64->64 s2 then 2x s1; stage2: 64->96 s2 then s1; stage3: 96->128 s1 (channels change) then s1
    assert flags == [[False, True, True], [False, True, True], [False, True, True]], f"residual flags {flags}"


@pytest.mark.parametrize("hw", [(16, 32), (12, 20), (32, 64), (2, 3), (7, 5)])
def test_exact_pool_equals_adaptive_avg_pool(hw):
    x = torch.randn(2, 4, *hw, dtype=torch.float32)
    for bins in (1, 2, 3, 6):
        got = ExactAdaptiveAvgPool2d(bins)(x)
        want = F.adaptive_avg_pool2d(x, bins)
        err = (got - want).abs().max().item()
        assert err < 1e-6, f"bins {bins} on {hw}: max abs diff {err}"


def test_input_size_not_multiple_of_32_is_refused():
    with pytest.raises(ValueError, match="multiples of 32"):
        FastSCNN()(torch.zeros(1, 3, 100, 96))
