"""LCFA network, fused step and checkpoint checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from decompgrind.services.lcfa import model
from decompgrind.services.lcfa.model import Architecture, CheckpointError, LCFANet, Normalization
from decompgrind.services.lcfa.step import FusedStep, TorchStep, make_step
from test_lcfa_dataset import one_thread  # noqa: F401 (fixture)


def random_norm(seed: int = 0, skip=(1.0, 0.0, 1.0, 0.0, -1.0, -1.0)) -> Normalization:
    rng = np.random.default_rng(seed)
    return Normalization(in_mean=rng.normal(size=6), in_std=rng.uniform(0.5, 2, 6), out_mean=rng.normal(size=6),
                         out_std=rng.uniform(0.5, 2, 6), zl_std=rng.uniform(0.5, 2, 6), skip=np.array(skip))


def reference(net: LCFANet, norm: Normalization, zs: np.ndarray) -> np.ndarray:
    """The whole sequence through torch's nn.LSTM in float64 (the ground truth)."""
    ref = LCFANet(net.arch).double()
    ref.load_state_dict({k: v.double() for k, v in net.state_dict().items()})
    with torch.no_grad():
        out, _ = ref(torch.as_tensor((zs - norm.in_mean) / norm.in_std)[None])
    return model.predict_zl(out[0].numpy(), zs, norm)


@pytest.mark.parametrize("hidden,layers,residual", [(512, 4, True), (32, 2, False)])
def test_fused_step_matches_nn_lstm(hidden, layers, residual):
    torch.manual_seed(hidden)
    net = LCFANet(Architecture(hidden=hidden, layers=layers, residual=residual))
    with torch.no_grad():   # trained-like gates: larger weights than the default init saturate some units
        for p in net.parameters():
            p.mul_(3.0)
    norm = random_norm(hidden) if residual else random_norm(hidden, skip=np.zeros(6))
    rng = np.random.default_rng(1)
    zs = norm.in_mean + norm.in_std * rng.normal(size=(120, 6))
    ref = reference(net, norm, zs)
    fused, module = FusedStep(net, norm), TorchStep(net, norm, "cpu")
    got_fused = np.array([fused.step(z) for z in zs])
    got_module = np.array([module.step(z) for z in zs])
    scale = np.abs(ref).max(0)
    assert np.abs(got_fused - ref).max() <= 1e-5 * max(1.0, scale.max())
    assert np.abs(got_module - ref).max() <= 1e-5 * max(1.0, scale.max())
    # reset: the state starts from zero again, exactly like a new sequence
    fused.reset()
    again = np.array([fused.step(z) for z in zs[:10]])
    np.testing.assert_array_equal(again, got_fused[:10])
    assert isinstance(make_step(net, norm, "cpu"), FusedStep)


def save_small(path, hidden=16, layers=2, **kw) -> str:
    net = LCFANet(Architecture(hidden=hidden, layers=layers))
    return model.save_checkpoint(path, net, random_norm(), np.full(6, -1.0), np.full(6, 1.0),
                                 settings={"decimation": 50}, recordings=[{"path": "x.mcap", "sha256": "0" * 64,
                                                                           "episodes": 1}], **kw)


def test_checkpoint_round_trip_keeps_metadata(tmp_path):
    path = tmp_path / "m.pt"
    model_id = save_small(path)
    ck = model.load_checkpoint(path)
    assert ck.model_id == model_id and model_id.startswith("lcfa-2x16-")
    assert ck.arch == Architecture(hidden=16, layers=2)
    assert ck.recordings[0]["sha256"] == "0" * 64 and ck.settings == {"decimation": 50}
    assert ck.git_commit and ck.git_commit != ""
    lo, hi = ck.clip_range(0.1)   # the range was [-1, 1]: 2 wide, widened by the floor span where wider
    np.testing.assert_allclose(lo, -1 - 0.1 * np.maximum(2.0, model.CLIP_SPAN))
    np.testing.assert_allclose(hi, 1 + 0.1 * np.maximum(2.0, model.CLIP_SPAN))


def test_corrupt_checkpoint_fails_clearly(tmp_path):
    good = tmp_path / "good.pt"
    save_small(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:300])
    with pytest.raises(CheckpointError, match=r"truncated\.pt: not a readable checkpoint"):
        model.load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 1000)
    with pytest.raises(CheckpointError, match=r"garbage\.pt: not a readable checkpoint"):
        model.load_checkpoint(garbage)
    with pytest.raises(CheckpointError, match=r"missing\.pt: no such checkpoint file"):
        model.load_checkpoint(tmp_path / "missing.pt")


def _rewrite(src, dst, **changes):
    blob = torch.load(src, weights_only=True)
    blob.update(changes)
    torch.save(blob, dst)
    return dst


def test_checkpoint_for_another_architecture_fails_clearly(tmp_path):
    small = tmp_path / "small.pt"
    save_small(small, hidden=16, layers=2)
    # weights of a 2x16 network under metadata that claims the paper's 4x512
    claimed = _rewrite(small, tmp_path / "claimed.pt", architecture={**model.asdict(Architecture()), "hidden": 512,
                                                                      "layers": 4})
    with pytest.raises(CheckpointError, match=r"claimed\.pt: weights do not match the declared architecture "
                                              r"\(lstm 4x512 residual\)"):
        model.load_checkpoint(claimed)
    gru = _rewrite(small, tmp_path / "gru.pt", architecture={**model.asdict(Architecture()), "kind": "gru"})
    with pytest.raises(CheckpointError, match=r"gru\.pt: bad metadata: architecture kind 'gru' is not supported"):
        model.load_checkpoint(gru)
    with pytest.raises(CheckpointError, match=r"small\.pt: checkpoint is for lstm 2x16 residual, "
                                              r"expected lstm 4x512 residual"):
        model.load_checkpoint(small, expect=Architecture())


def test_checkpoint_that_does_not_match_its_metadata_fails_clearly(tmp_path):
    good = tmp_path / "good.pt"
    save_small(good)
    blob = torch.load(good, weights_only=True)
    missing = tmp_path / "missing-keys.pt"
    torch.save({k: v for k, v in blob.items() if k not in ("normalization", "recordings")}, missing)
    with pytest.raises(CheckpointError, match=r"missing-keys\.pt: incomplete checkpoint: missing normalization, "
                                              r"recordings"):
        model.load_checkpoint(missing)
    state = {k: v.clone() for k, v in blob["state_dict"].items()}
    state["head.bias"] += 1.0
    tampered = _rewrite(good, tmp_path / "tampered.pt", state_dict=state)
    with pytest.raises(CheckpointError, match=r"tampered\.pt: model_id .* does not match the weights"):
        model.load_checkpoint(tampered)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else", "weights": 1}, other)
    with pytest.raises(CheckpointError, match=r"other\.pt: not an LCFA checkpoint"):
        model.load_checkpoint(other)
    bad_norm = _rewrite(good, tmp_path / "bad-norm.pt", normalization={**blob["normalization"], "in_std": [0.0] * 6})
    with pytest.raises(CheckpointError, match=r"bad-norm\.pt: bad metadata: normalization\.in_std must be positive"):
        model.load_checkpoint(bad_norm)
    bad_skip = _rewrite(good, tmp_path / "bad-skip.pt", normalization={**blob["normalization"], "skip": [0.5] * 6})
    with pytest.raises(CheckpointError, match=r"bad-skip\.pt: bad metadata: normalization\.skip must hold"):
        model.load_checkpoint(bad_skip)


def test_skip_is_chosen_from_the_data_and_never_for_forces():
    rng = np.random.default_rng(0)
    n = 2000
    x_f = rng.uniform(-0.02, 0.0, n)          # the follower moves over 20 mm
    gap = 0.004 + 0.001 * rng.normal(size=n)   # the leader leads by about 4 mm
    f_n = 5 + rng.normal(size=n)
    z_f = np.stack([x_f, 1e-3 * rng.normal(size=n), 1e-3 * rng.normal(size=n), 1e-3 * rng.normal(size=n),
                    -f_n, 0.6 * f_n], axis=1)
    z_l = np.stack([x_f + gap, 1e-5 * rng.normal(size=n), z_f[:, 2] + 1e-5 * rng.normal(size=n),
                    1e-5 * rng.normal(size=n), f_n, -0.6 * f_n], axis=1)
    norm = Normalization.fit(z_f, z_l, residual=True)
    # x0 and dx0 follow the follower (skip); x1, dx1 are held by the hand (no skip); forces never
    np.testing.assert_array_equal(norm.skip, [1, 0, 1, 0, 0, 0])
    assert norm.out_mean[0] == pytest.approx(0.004, abs=2e-4)   # the network predicts the gap
    np.testing.assert_array_equal(Normalization.fit(z_f, z_l, residual=False).skip, np.zeros(6))
