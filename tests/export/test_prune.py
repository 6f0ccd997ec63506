"""Channel pruning and the SiLU->ReLU swap."""

from __future__ import annotations

import copy

import pytest
import torch

import models
from earlap.errors import UserError
from export.activation import count_activations, swap_to_relu
from export.prune import check_round_to, count_macs, count_params, prune_once, prune_to_target


def _conv_channels(model):
    return {n: (m.in_channels, m.out_channels) for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)}


@pytest.fixture(scope="module")
def pruned(make_tiny_model):
    torch.manual_seed(0)
    m = make_tiny_model()
    return m, prune_to_target(m, size=0.2, round_to=8, progress=False, max_iter=4)


def test_pruning_meets_the_target_and_rounds_channels(pruned):
    original, res = pruned
    p0 = sum(p.numel() for p in original.parameters())  # independent count
    p1 = sum(p.numel() for p in res.model.parameters())
    assert res.params_before == p0 and res.params_after == p1
    assert 1 - p1 / p0 >= 0.2  # at least the target
    assert abs(res.achieved - (1 - p1 / p0)) < 1e-9
    before, after = _conv_channels(original), _conv_channels(res.model)
    changed = [n for n in before if before[n] != after[n]]
    assert changed, "nothing was pruned"
    det = f"model.{len(original.model) - 1}."
    for n in changed:
        cin, cout = after[n]
        if n.startswith(det):  # Detect's output convs: inputs follow the neck, outputs never change
            assert cout == before[n][1], f"Detect conv {n} lost output channels"
            assert cin % 8 == 0
            continue
        assert (cout == before[n][1] or cout % 8 == 0) and (cin == before[n][0] or cin % 8 == 0), (n, before[n], after[n])
    assert check_round_to(original, res.model, 8) == []
    # The caller's model is untouched.
    assert _conv_channels(original) == before


def test_pruned_model_runs_and_decodes(pruned):
    original, res = pruned
    m = res.model.eval()
    x = torch.rand(1, 3, 192, 320)
    with torch.no_grad():
        y, raw = m(x)
        y0, _ = original.eval()(x)
    assert y.shape == y0.shape  # same anchors, same output rows
    assert torch.isfinite(y).all()
    assert len(raw) == len(original.model[-1].m)
    # Detect output convs keep their shape (na * (5 + nc)).
    for a, b in zip(m.model[-1].m, original.model[-1].m):
        assert a.out_channels == b.out_channels


def test_pruned_model_trains_one_step(pruned):
    _, res = pruned
    m = copy.deepcopy(res.model).train()
    out = m(torch.rand(2, 3, 64, 64))
    loss = sum(o.float().square().mean() for o in out)
    loss.backward()
    assert all(p.grad is not None for p in m.parameters() if p.requires_grad)


def test_pruned_checkpoint_round_trip(pruned, tmp_path):
    _, res = pruned
    p = tmp_path / "pruned.pt"
    models.save_checkpoint(res.model, p)
    back = models.load_model(p)
    assert _conv_channels(back) == _conv_channels(res.model)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(back.eval()(x)[0], res.model.eval()(x)[0], atol=1e-5)


def test_macs_target(make_tiny_model):
    m = make_tiny_model()
    res = prune_to_target(m, macs=0.25, round_to=8, progress=False, max_iter=3)
    assert res.by == "macs" and 1 - res.macs_after / res.macs_before >= 0.25


def test_mac_counter_against_hand_count():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, 2, 1), torch.nn.Conv2d(8, 4, 1))
    # conv1: out 8 x 16 x 16, 3*3*3 per output; conv2: out 4 x 16 x 16, 8 per output
    assert count_macs(_Wrap(net), (32, 32)) == 8 * 16 * 16 * 27 + 4 * 16 * 16 * 8


class _Wrap(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, x):
        return self.net(x)


def test_bn_importance_option(make_tiny_model):
    m = make_tiny_model()
    p = prune_once(m, 0.3, round_to=8, importance="bn")
    assert count_params(p) < count_params(m)


def test_channel_counts_round_to_the_nearest_multiple_through_torch_prunings_hook(make_tiny_model, monkeypatch):
    """export.prune overrides torch-pruning's BasePruner._round_to (it has no public option for the
    rounding direction): the override must still be what torch-pruning calls."""
    from export.prune import _pruner_class

    cls = _pruner_class()
    nearest = cls._round_to
    # 64 channels, 27 to prune: 37 kept -> 40 (torch-pruning's own rounding keeps 32); 30: 34 -> 32
    assert nearest(None, 27, 64, 8) == 24 and nearest(None, 30, 64, 8) == 32
    assert nearest(None, 3, 6, 8) == 0  # fewer channels than one multiple: left as they are
    calls = []

    def spy(self, n_pruned, current_channels, round_to):
        calls.append((n_pruned, current_channels, round_to))
        return nearest(self, n_pruned, current_channels, round_to)

    monkeypatch.setattr(cls, "_round_to", spy)
    prune_once(make_tiny_model(), 0.3, round_to=8)
    assert calls and all(r == 8 for _, _, r in calls)


def test_a_torch_pruning_without_the_rounding_hook_is_refused(monkeypatch):
    import torch_pruning as tp

    from export.prune import _pruner_class

    monkeypatch.delattr(tp.pruner.BasePruner, "_round_to")
    _pruner_class.cache_clear()
    try:
        with pytest.raises(RuntimeError, match="torch-pruning"):
            _pruner_class()
    finally:
        _pruner_class.cache_clear()


def test_bad_pruning_targets(make_tiny_model):
    m = make_tiny_model()
    for kw in ({"size": 1.0}, {"size": 0.0}, {"macs": 1.5}, {"size": 0.2, "macs": 0.2}, {}):
        with pytest.raises(UserError):
            prune_to_target(m, progress=False, **kw)
    with pytest.raises(UserError, match="^importance 'taylor'"):
        prune_once(m, 0.1, importance="taylor")


# --------------------------------------------------------------------------------------------------
def test_relu_swap_leaves_no_silu(make_tiny_model):
    m = make_tiny_model("silu")
    assert count_activations(m).get("SiLU", 0) > 0
    r, n = swap_to_relu(m)
    acts = count_activations(r)
    assert "SiLU" not in acts and acts["ReLU"] == n == count_activations(m)["SiLU"]
    assert r.act == "relu" and r.cfg["act"] == "relu"
    assert m.act == "silu" and count_activations(m).get("ReLU", 0) == 0  # the original is untouched


def test_relu_swap_equals_a_model_built_with_relu(make_tiny_model):
    """Independent reference: models' own act="relu" build with the same weights."""
    m = make_tiny_model("silu").eval()
    r, _ = swap_to_relu(m)
    ref = models.build_model("yolov5n", nc=m.nc, act="relu")
    ref.load_state_dict(m.state_dict())
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(r.eval()(x)[0], ref.eval()(x)[0], atol=1e-6)
        assert not torch.allclose(r(x)[0], m(x)[0], atol=1e-3)  # the swap did change the function


def test_relu_swap_leaves_no_sigmoid_in_the_graph(make_tiny_model, tmp_path):
    """In ONNX, SiLU is Sigmoid + Mul: after the swap the only Sigmoids are Detect's decode (one per level)."""
    import onnx

    from export.onnx_export import export_core, prepare_for_export

    m = make_tiny_model("silu")
    r, _ = swap_to_relu(m)
    nl = len(m.model[-1].m)
    for model, n_sig in ((m, None), (r, nl)):
        g = export_core(prepare_for_export(model.eval()), (64, 64))
        ops = [n.op_type for n in g.graph.node]
        if n_sig is None:
            assert ops.count("Sigmoid") > nl
        else:
            assert ops.count("Sigmoid") == n_sig and "Relu" in ops
