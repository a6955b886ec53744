"""The `precision` switch (mixed precision, torch.autocast): its config field, that CPU ignores it, that the
model and the sparse engine run under autocast, and the fp16 GradScaler's place in the checkpoints.

Autocast only applies on CUDA, where the sparse engine takes its torch-ops pair loop. The autocast-safety tests
run that CUDA code path on CPU: torch.autocast("cpu", bfloat16) with the numba kernels switched off.
"""

from __future__ import annotations

import contextlib
import json
import math

import pytest
import torch

import btc_model.sparse.conv as conv_module
import btc_model.train as train_module
from btc_model.boxes import iou3d
from btc_prep.errors import InputError
from btc_model.config import ConfigError, config_from_dict
from btc_model.data.collate import collate
from btc_model.detector import BtcDet
from btc_model.point_pool import PointBranch
from btc_model.precision import autocast, float_outputs, grad_scaler
from btc_model.roi_head import DenseGridAggregation
from btc_model.sparse import SparseConv3d, SparseTensor, SubMConv3d
from btc_model.train import TrainState, build_optimizer, dataset_from_config, load_checkpoint, save_checkpoint, train
from conftest import synth_sources, tiny_config_tables

pytestmark = pytest.mark.usefixtures("torch_one_thread")

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Two small synthetic frames (as in test_config_fields.py)."""
    return synth_sources(tmp_path_factory.mktemp("synth"), distance_range=(6.0, 22.0), n_beams=32,
                         azimuth_step_deg=0.4, max_range=40.0)


def tiny(**overrides):
    """synth_tiny.toml on a 25.6 m x 25.6 m range, batch 1, with dotted-key overrides."""
    return config_from_dict(tiny_config_tables({"data": {"point_cloud_range": [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]},
                                                "optim": {"batch_size": 1, "epochs": 2}}, **overrides))


@pytest.fixture
def torch_pair_loop(monkeypatch):
    """The sparse engine's torch-ops pair loop, the one CUDA tensors take."""
    monkeypatch.setattr(conv_module, "_USE_DIRECT_KERNELS", False)


def _losses(log) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in log.read_text().splitlines()]


# ---------------------------------------------------------------------------------------------- config

def test_precision_field_choices():
    assert tiny().precision == "fp32"
    for name in ("fp32", "bf16", "fp16"):
        assert tiny(precision=name).precision == name
    with pytest.raises(ConfigError, match="precision"):
        tiny(precision="fp64")
    with pytest.raises(ConfigError, match="precision"):
        tiny(precision=16)


def test_cpu_ignores_the_switch():
    assert isinstance(autocast("bf16", "cpu"), contextlib.nullcontext)
    assert isinstance(autocast("fp32", "cuda"), contextlib.nullcontext)
    for name in ("fp32", "bf16", "fp16"):
        assert not grad_scaler(name, "cpu").is_enabled()
    assert not grad_scaler("bf16", "cuda").is_enabled()  # bf16 has fp32's exponent range: nothing underflows


def test_train_runs_forward_and_loss_under_the_configs_autocast(scenes, tmp_path, monkeypatch):
    """train() asks btc_model.precision for the autocast context and the gradient scaler with the config's
    precision and its device, once per run for the scaler and once per step for the context, and computes the
    forward and the loss inside that context (test_cpu_ignores_the_switch covers what the context is on CPU)."""
    calls = {"autocast": [], "grad_scaler": [], "forward": [], "loss": []}
    depth = [0]  # how many spied autocast contexts are open

    def spy_autocast(precision, device):
        calls["autocast"].append((precision, torch.device(device)))

        @contextlib.contextmanager
        def entered():
            with autocast(precision, device):
                depth[0] += 1
                try:
                    yield
                finally:
                    depth[0] -= 1
        return entered()

    def spy_grad_scaler(precision, device):
        calls["grad_scaler"].append((precision, torch.device(device)))
        return grad_scaler(precision, device)

    def inside(name, method):
        def run(self, *args, **kwargs):
            calls[name].append(depth[0])
            return method(self, *args, **kwargs)
        return run

    monkeypatch.setattr(train_module, "autocast", spy_autocast)
    monkeypatch.setattr(train_module, "grad_scaler", spy_grad_scaler)
    monkeypatch.setattr(BtcDet, "forward", inside("forward", BtcDet.forward))
    monkeypatch.setattr(BtcDet, "loss", inside("loss", BtcDet.loss))
    train(tiny(precision="bf16"), scenes, tmp_path / "run", max_steps=1, progress=False)
    cpu = torch.device("cpu")
    assert calls["autocast"] == [("bf16", cpu)]
    assert calls["grad_scaler"] == [("bf16", cpu)]
    assert calls["forward"] == [1] and calls["loss"] == [1]


# ------------------------------------------------------------------------------------- autocast safety

def _sites(seed: int, channels: int, shape=(6, 7, 8), per_sample=60) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    volume = shape[0] * shape[1] * shape[2]
    coords = []
    for b in range(2):
        flat = torch.randperm(volume, generator=g)[:per_sample].sort().values
        coords.append(torch.stack([torch.full_like(flat, b), flat // (shape[1] * shape[2]),
                                   flat % (shape[1] * shape[2]) // shape[2], flat % shape[2]], dim=1))
    return SparseTensor(torch.randn(2 * per_sample, channels, generator=g), torch.cat(coords).to(torch.int32),
                        shape, 2)


@pytest.mark.parametrize("layer", [
    lambda: SubMConv3d(16, 32, 3, bias=True),
    lambda: SparseConv3d(16, 24, 3, stride=2, padding=1, bias=False),
    lambda: SubMConv3d(32, 1, 3, bias=True),  # Omega's narrow head: the multiply-first path
], ids=["subm", "strided", "narrow"])
@pytest.mark.parametrize("input_dtype", [torch.float32, torch.bfloat16])
def test_sparse_conv_under_autocast(layer, input_dtype, torch_pair_loop):
    """Forward and backward under autocast (CUDA's code path, run on CPU) agree with fp32, also for input
    features that an autocast op upstream left in bf16."""
    torch.manual_seed(0)
    conv = layer()
    x = _sites(1, conv.in_channels)
    feats = x.features.to(input_dtype).requires_grad_()
    ref_feats = feats.detach().float().requires_grad_()
    ref = conv(SparseTensor(ref_feats, x.indices, x.spatial_shape, 2))
    ref.features.square().sum().backward()
    ref_grads = [p.grad.clone() for p in conv.parameters()]
    conv.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(SparseTensor(feats, x.indices, x.spatial_shape, 2))
    assert out.features.dtype == torch.float32  # the engine accumulates and hands on float32
    out.features.square().sum().backward()
    assert feats.grad.dtype == input_dtype
    torch.testing.assert_close(out.features, ref.features, rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(feats.grad.float(), ref_feats.grad, rtol=2e-2, atol=5e-2)
    for p, want in zip(conv.parameters(), ref_grads):
        torch.testing.assert_close(p.grad, want, rtol=2e-2, atol=5e-2)


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [{}, {"model.roi.point_branches": True, "model.roi.aggregation": "sparse"}],
                         ids=["tiny", "paper-head"])
def test_model_is_autocast_safe(scenes, overrides, torch_pair_loop):
    """One training step and one inference of the whole model under autocast, on CUDA's code path (the torch-ops
    sparse loop) run on CPU with bf16: finite losses, gradients of the fp32 step's size, float32 boxes out of
    post-processing. On a CPU with native bf16 kernels (AVX512-BF16) this also runs oneDNN's bf16 kernels,
    which is where the dense ROI aggregation's gradients blew up while it ran in bf16."""
    config = tiny(**overrides)
    batch = collate([dataset_from_config(config, scenes, training=True)[0]])
    torch.manual_seed(0)
    model = BtcDet(config)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = model.loss(model.train()(batch), batch)
    assert all(torch.isfinite(v).all() for v in losses.values()), losses
    losses["total"].backward()
    grads = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    assert grads and all(torch.isfinite(g).all() for g in grads.values())
    # Finite is not enough: a faulty reduced-precision kernel can also return finite gradients of 1e37. Each
    # parameter's largest gradient stays within a small factor of the fp32 step's.
    torch.manual_seed(0)
    reference = BtcDet(config)
    reference.loss(reference.train()(batch), batch)["total"].backward()
    for name, p in reference.named_parameters():
        if name in grads:
            assert grads[name].abs().max() <= 10 * p.grad.abs().max() + 1e-3, name
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        output = float_outputs(model.eval()(batch))
    detections = model.detect(output)
    assert detections and all(d.boxes.dtype == torch.float32 and torch.isfinite(d.boxes).all() for d in detections)


def test_dense_roi_aggregation_computes_in_float32_under_autocast():
    """The dense aggregation leaves autocast: under bf16 it gives what it gives without autocast, in float32,
    and so do its gradients (its bf16 kernels are the ones that failed on native-bf16 CPUs)."""
    torch.manual_seed(0)
    module = DenseGridAggregation(8, (2, 2, 2))
    cells = torch.relu(torch.randn(12, 2, 4, 6, 8)).permute(0, 4, 1, 2, 3)  # channels-last, as pooled
    runs = []
    for enabled in (False, True):
        module.zero_grad()
        x = cells.detach().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            out = module(x)
        assert out.dtype == torch.float32 and out.shape == (12, 8)
        out.square().sum().backward()
        runs.append([out.detach(), x.grad, *(p.grad.clone() for p in module.parameters())])
    for got, want in zip(runs[1], runs[0]):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_roi_head_positions_stay_float32_under_autocast(scenes, torch_pair_loop, monkeypatch):
    """Point coordinates reach the point branches in float32 under bf16 autocast, with the dense aggregation
    (whose output dtype they once followed)."""
    seen = []
    forward = PointBranch.forward

    def spy(self, points, rois, roi_batch, centres):
        seen.append((points.xyz.dtype, rois.dtype, centres.dtype))
        return forward(self, points, rois, roi_batch, centres)

    monkeypatch.setattr(PointBranch, "forward", spy)
    config = tiny(**{"model.roi.point_branches": True, "model.roi.aggregation": "dense"})
    batch = collate([dataset_from_config(config, scenes, training=True)[0]])
    torch.manual_seed(0)
    model = BtcDet(config)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        model.eval()(batch)
    assert seen and all(dtypes == (torch.float32,) * 3 for dtypes in seen), seen


# ---------------------------------------------------------------------------------------- GradScaler

def test_checkpoint_round_trips_the_scaler_state(scenes, tmp_path):
    config = tiny(precision="fp16")
    result = train(config, scenes, tmp_path / "run", max_steps=1, progress=False)
    assert load_checkpoint(result.checkpoint)["scaler"] == {}  # fp16 on CPU: the scaler is disabled
    scaler = torch.amp.GradScaler("cpu", init_scale=512.0, growth_interval=3)
    scaler.scale(torch.ones((), requires_grad=True))  # the scale tensor exists from the first scale() on
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 4)
    save_checkpoint(tmp_path / "ckpt.pt", model, optimizer, scheduler, TrainState(1, 2, scaler.state_dict()), config)
    restored = torch.amp.GradScaler("cpu")
    restored.load_state_dict(load_checkpoint(tmp_path / "ckpt.pt")["scaler"])
    assert restored.state_dict() == scaler.state_dict()


def test_resume_restores_an_enabled_scaler(scenes, tmp_path, monkeypatch):
    """An enabled scaler (the CPU one standing in for fp16 on CUDA) resumes with the scale it had: the resumed
    run logs what the uninterrupted one does."""
    monkeypatch.setattr(train_module, "grad_scaler",
                        lambda precision, device: torch.amp.GradScaler("cpu", init_scale=2.0 ** 10, growth_interval=1))
    config = tiny()
    whole = train(config, scenes, tmp_path / "whole", max_steps=3, progress=False)
    train(config, scenes, tmp_path / "parts", max_steps=2, progress=False)
    assert load_checkpoint(tmp_path / "parts" / "latest.pt")["scaler"]["scale"] == 2.0 ** 12  # grew each step
    resumed = train(config, scenes, tmp_path / "parts", resume=True, max_steps=3, progress=False)
    assert _losses(resumed.log) == _losses(whole.log)
    assert resumed.state.scaler == whole.state.scaler


def test_checkpoint_without_scaler_still_loads_and_resumes(scenes, tmp_path):
    config = tiny(precision="fp16")
    result = train(config, scenes, tmp_path, max_steps=1, progress=False)
    old = torch.load(result.checkpoint, weights_only=False)
    del old["scaler"]  # written before the precision switch existed
    torch.save(old, result.checkpoint)
    assert "scaler" not in load_checkpoint(result.checkpoint)
    resumed = train(config, scenes, tmp_path, resume=True, max_steps=2, progress=False)
    assert resumed.state.step == 2


def test_checkpoint_with_a_bad_scaler_entry_is_refused(scenes, tmp_path):
    result = train(tiny(), scenes, tmp_path, max_steps=1, progress=False)
    ckpt = torch.load(result.checkpoint, weights_only=False)
    ckpt["scaler"] = [1.0]
    torch.save(ckpt, result.checkpoint)
    with pytest.raises(InputError, match="scaler"):
        load_checkpoint(result.checkpoint)


# ------------------------------------------------------------------------------------------------ CUDA

@cuda
@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_cuda_mixed_precision_trains_and_detects_like_fp32(scenes, tmp_path, precision):
    if precision == "bf16" and not torch.cuda.is_bf16_supported():
        pytest.skip("this GPU has no bf16")
    config = tiny(precision=precision)
    result = train(config, scenes, tmp_path / "run", device="cuda", max_steps=4, progress=False)
    records = _losses(result.log)
    assert len(records) == 4
    assert all(math.isfinite(r[k]) for r in records for k in r if k not in ("epoch", "step", "lr"))
    if precision == "fp16":
        assert result.state.scaler["scale"] > 0
    else:
        assert result.state.scaler == {}  # bf16 needs no loss scaling
    model = result.model.eval()
    batch = collate([dataset_from_config(config, scenes, training=False)[0]]).to("cuda")
    boxes = {}
    for name in ("fp32", precision):
        with torch.no_grad(), autocast(name, "cuda"):
            output = float_outputs(model(batch))
        boxes[name] = model.detect(output)[0].boxes
    assert boxes[precision].dtype == torch.float32
    reference, mixed = boxes["fp32"][:10].double(), boxes[precision].double()
    if len(reference):
        assert len(mixed)
        matched = iou3d(reference, mixed).max(dim=1).values >= 0.5
        assert matched.float().mean() >= 0.7, (reference, mixed)
