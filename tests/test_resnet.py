"""Our ResNet-18 (imaginenav_train.resnet) against torchvision's: same keys, same seeded init, same outputs,
and the same int8 model from the same calibration; and the evaluation path no longer imports torchvision."""

import subprocess
import sys
import warnings

import pytest
import torch

from imaginenav_train.resnet import resnet18

tv_models = pytest.importorskip("torchvision.models")
tv_quant = pytest.importorskip("torchvision.models.quantization")


def _pair(quantizable: bool, seed: int = 3, num_classes: int = 1000):
    torch.manual_seed(seed)
    if quantizable:
        a = tv_quant.resnet18(weights=None, quantize=False, num_classes=num_classes)
    else:
        a = tv_models.resnet18(weights=None, num_classes=num_classes)
    torch.manual_seed(seed)
    b = resnet18(num_classes=num_classes, quantizable=quantizable)
    return a, b


@pytest.mark.parametrize("quantizable", [False, True])
def test_same_state_dict_and_seeded_init_as_torchvision(quantizable):
    a, b = _pair(quantizable, num_classes=7)
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert sa[k].shape == sb[k].shape, k
        assert torch.equal(sa[k], sb[k]), k
    # a different seed gives different weights (the comparison above is not vacuous)
    torch.manual_seed(4)
    assert not torch.equal(resnet18(num_classes=7).conv1.weight, sb["conv1.weight"])


def test_same_forward_as_torchvision_in_train_and_eval_mode():
    a, b = _pair(False)
    x = torch.randn(3, 3, 64, 64)
    for train in (True, False):
        a.train(train)
        b.train(train)
        with torch.no_grad():
            assert torch.equal(a(x), b(x))
    # BatchNorm running statistics moved identically in train mode
    assert torch.equal(a.bn1.running_mean, b.bn1.running_mean)


def _int8(m, x):
    import torch.ao.quantization as tq

    from imaginenav_train.int8 import _backbone_class

    m.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fuse_model(is_qat=False)
        m.qconfig = tq.get_default_qconfig("fbgemm")
        m.fc.qconfig = None
        tq.prepare(m, inplace=True)
        with torch.no_grad():
            m(x)
        obs = {k: v.clone() for k, v in m.state_dict().items() if "activation_post_process" in k}
        tq.convert(m, inplace=True)
    with torch.no_grad():
        return obs, _backbone_class()(m)(x)


def test_quantizable_variant_gives_torchvision_observers_and_int8_features():
    if "fbgemm" not in torch.backends.quantized.supported_engines:
        pytest.skip("no fbgemm engine in this torch build")
    torch.backends.quantized.engine = "fbgemm"
    a, b = _pair(True)
    x = torch.randn(4, 3, 64, 64)
    oa, fa = _int8(a, x)
    ob, fb = _int8(b, x)
    assert list(oa) == list(ob) and len(oa) > 100
    assert all(torch.equal(oa[k], ob[k]) for k in oa)
    assert fa.shape == (4, 512)
    assert torch.equal(fa, fb)


def test_fuse_model_needs_the_quantizable_variant():
    with pytest.raises(ValueError, match="quantizable=True"):
        resnet18().fuse_model()


def test_where2imagine_inference_does_not_import_torchvision(tmp_path):
    """The evaluation workers' model path (float and int8 Where2Imagine) stays free of torchvision's import
    cost (~1.8 s a process)."""
    code = (
        "import sys\n"
        "from imaginenav_train.models import build_where2imagine\n"
        "from imaginenav_train.int8 import prepared_backbone\n"
        "m = build_where2imagine({})\n"
        "prepared_backbone(m)\n"
        "print('torchvision' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
