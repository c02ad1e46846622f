"""The multitask CVAE: exact linear decoders, precompute shapes, configs, checkpoints, losses."""

import numpy as np
import pytest
import torch

from networks import NetworkConfig, SceneCodeNet, load_model, precompute
from networks.checkpoint import load_checkpoint, save_checkpoint
from networks.losses import kl_standard_normal, masked_cross_entropy, proximity_l1_uncertainty
from networks.metrics import evaluate
from networks.resnet import ResNet
from networks.toy_data import toy_frames
from scenecode_graph.errors import ModelError
from scenecode_graph.geometry import image_pyramid

W, H = 64, 32


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = SceneCodeNet(NetworkConfig(width=W, height=H, code_size=8, decoder_width=16,
                                   recognition_width=8))
    # perturb BN statistics so eval mode is not the identity normalisation
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.1, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
    return m.eval()


def test_decoders_are_exactly_linear_in_the_codes(model):
    frames = toy_frames(3, W, H, seed=1)
    dec = precompute(model, frames, levels=1)
    rgb = torch.from_numpy(np.stack([f.rgb.transpose(2, 0, 1) for f in frames]))
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        cd, cs = (3 * torch.randn(3, 8, generator=gen) for _ in range(2))
        with torch.no_grad():
            out = model(rgb, cd, cs)
        for i in range(3):
            p = out["proximity"][i].double().numpy()
            s = out["logits"][i].double().numpy().transpose(1, 2, 0)
            lin_p = dec[i][0].proximity(cd[i].double().numpy())
            lin_s = dec[i][0].logits(cs[i].double().numpy())
            assert np.abs(p - lin_p).max() <= 1e-5 * (1 + np.abs(p).max())
            assert np.abs(s - lin_s).max() <= 1e-5 * (1 + np.abs(s).max())
            # and not trivially: the code changes the prediction
            assert np.abs(lin_p - dec[i][0].prox0).max() > 1e-3
    # b does not depend on the code
    with torch.no_grad():
        b0 = model(rgb)["uncertainty"]
    assert torch.equal(b0, out["uncertainty"]) and (b0 > 0).all()


def test_precompute_shapes_cameras_and_intensity_at_every_level(model):
    frames = toy_frames(2, W, H, seed=2)
    dec = precompute(model, frames, levels=3)
    assert len(dec) == 2 and all(len(d) == 3 for d in dec)
    for f, levels in zip(frames, dec):
        grey = image_pyramid(f.gray, 3)
        for lvl, d in enumerate(levels):
            h, w = H >> lvl, W >> lvl
            assert d.level == lvl and d.camera == f.camera.level(lvl)
            assert d.prox0.shape == (h, w) and d.prox_jacobian.shape == (h, w, 8)
            assert d.logits0.shape == (h, w, 13) and d.logits_jacobian.shape == (h, w, 13, 8)
            assert d.uncertainty.shape == (h, w) and (d.uncertainty > 0).all()
            assert d.prox0.dtype == np.float64 and d.logits_jacobian.dtype == np.float64
            np.testing.assert_allclose(d.intensity, grey[lvl], atol=1e-6)
    # level 1 is the 2x2 average of level 0 (exact for linear decoders), field by field
    c = np.linspace(-1, 1, 8)
    p0 = dec[0][0].proximity(c)
    np.testing.assert_allclose(dec[0][1].proximity(c),
                               p0.reshape(H // 2, 2, W // 2, 2).mean((1, 3)), atol=1e-12)

    def halved(a):
        return a.reshape(H // 2, 2, W // 2, 2, *a.shape[2:]).mean((1, 3))
    fine, coarse = dec[1][0], dec[1][1]
    for name in ("prox0", "prox_jacobian", "logits0", "logits_jacobian", "uncertainty"):
        np.testing.assert_allclose(getattr(coarse, name), halved(getattr(fine, name)),
                                   atol=1e-12, err_msg=name)


def test_precompute_and_evaluate_use_eval_mode_and_restore_the_callers(model):
    """Batch-norm in train mode would normalise by the batch's own statistics: precompute and
    evaluate switch to eval mode and hand the model back in the mode they found it in."""
    from networks.metrics import evaluate
    frames = toy_frames(2, W, H, seed=3)
    ref = precompute(model, frames, levels=1)
    ref_scores = evaluate(model, frames)
    model.train()
    try:
        got = precompute(model, frames, levels=1)
        assert model.training  # the caller's mode, restored
        scores = evaluate(model, frames)
        assert model.training
    finally:
        model.eval()
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a[0].prox0, b[0].prox0)
        np.testing.assert_array_equal(a[0].logits_jacobian, b[0].logits_jacobian)
    assert scores == ref_scores


def test_linearise_is_per_image_and_leaves_the_batch_statistics_alone(model):
    """Called on a model in train mode, linearise still uses the running statistics: an
    image's maps do not depend on the batch, and the model's mode and buffers stay as they
    were."""
    frames = toy_frames(3, W, H, 4)
    rgb = torch.from_numpy(np.stack([f.rgb.transpose(2, 0, 1) for f in frames])).float()
    buffers = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    model.train()
    try:
        alone = model.linearise(rgb[:1])
        batch = model.linearise(rgb)
        assert model.training
    finally:
        model.eval()
    for a, b in zip(alone, batch):
        torch.testing.assert_close(a[0], b[0], rtol=0, atol=1e-4)  # train mode: 2e-2
    for k, v in model.state_dict().items():
        if k in buffers:
            assert torch.equal(v, buffers[k]), k


def test_precompute_resizes_other_sizes_or_refuses(model):
    big = toy_frames(1, 2 * W, 2 * H, seed=3)[0]
    dec = precompute(model, [big], levels=2)[0]
    assert dec[0].camera == big.camera.resized(W, H)
    with pytest.raises(ModelError, match=r"128x64 but the model takes 64x32"):
        precompute(model, [big], resize=False)
    with pytest.raises(ModelError, match="cameras="):
        precompute(model, torch.rand(1, 3, H, W))
    with pytest.raises(ModelError, match="model takes 64x32"):
        model(torch.rand(1, 3, 2 * H, W))


def test_precompute_refuses_a_proximity_scale_the_backend_does_not_use():
    m = SceneCodeNet(NetworkConfig(width=W, height=H, code_size=2, decoder_width=8,
                                   proximity_a=3.0)).eval()
    with pytest.raises(ModelError, match="proximity_a is 3.0, but .* PROXIMITY_A = 2.0 only"):
        precompute(m, toy_frames(1, W, H))


def test_discriminative_model_has_empty_jacobians():
    m = SceneCodeNet(NetworkConfig(width=W, height=H, code_size=0, decoder_width=8)).eval()
    d = precompute(m, toy_frames(1, W, H), levels=2)[0]
    assert (d[0].prox_jacobian.shape == (H, W, 0)
            and d[1].logits_jacobian.shape == (H // 2, W // 2, 13, 0))
    assert not hasattr(m, "depth_encoder")
    assert set(evaluate(m, toy_frames(2, W, H))) == {"discriminative"}


@pytest.mark.parametrize("name,channels", [("resnet_tiny", [16, 32, 64, 128]),
                                           ("resnet18", [64, 128, 256, 512]),
                                           ("resnet50", [256, 512, 1024, 2048])])
def test_backbones_give_strides_4_to_32(name, channels):
    net = ResNet(name).eval()
    with torch.no_grad():
        feats = net(torch.rand(1, 3, 64, 96))
    assert net.channels == channels
    assert [tuple(f.shape[1:]) for f in feats] == [(c, 64 // s, 96 // s)
                                                  for c, s in zip(channels, (4, 8, 16, 32))]


def test_config_json_round_trip_and_bad_values(tmp_path):
    cfg = NetworkConfig(backbone="resnet18", width=256, height=192, code_size=16)
    cfg.save(tmp_path / "c.json")
    assert NetworkConfig.load(tmp_path / "c.json") == cfg
    with pytest.raises(ModelError, match="multiples of 32"):
        NetworkConfig(width=100)
    with pytest.raises(ModelError, match="backbone 'vgg'"):
        NetworkConfig(backbone="vgg")
    (tmp_path / "bad.json").write_text('{"width": 64,\n "colour": 1}')
    with pytest.raises(ModelError, match=r"unknown NetworkConfig field\(s\) \['colour'\]"):
        NetworkConfig.load(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text('{"width": 64,\n "height": }')
    with pytest.raises(ModelError, match=r"broken.json:2: invalid JSON"):
        NetworkConfig.load(tmp_path / "broken.json")
    for text, named in (('{"width": "a"}', r"NetworkConfig.width must be an integer, got 'a'"),
                        ('{"width": true}', "NetworkConfig.width must be an integer, got True"),
                        ('{"proximity_a": "2"}', "proximity_a must be a number"),
                        ('"width"', "expected a JSON object, got str")):
        (tmp_path / "typed.json").write_text(text)
        with pytest.raises(ModelError, match=named):
            NetworkConfig.load(tmp_path / "typed.json")
    # a checkpoint's own config entry does not pass through the JSON reader
    with pytest.raises(ModelError, match="ckpt: a NetworkConfig must be a JSON object, got str"):
        NetworkConfig.from_dict("width", "ckpt")


def test_checkpoint_round_trip_mismatch_corrupt_and_truncated(model, tmp_path):
    path = tmp_path / "m.pt"
    save_checkpoint(path, model)
    loaded, _ = load_checkpoint(path, model.config)
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k
    other = NetworkConfig(width=W, height=H, code_size=16, decoder_width=16, recognition_width=8)
    with pytest.raises(ModelError, match=r"code_size=8 but the config asks for code_size=16"):
        load_checkpoint(path, other)
    # the config JSON beside a model file is checked too
    other.save(tmp_path / "m.json")
    with pytest.raises(ModelError, match="code_size"):
        load_model(path)
    model.config.save(tmp_path / "m.json")
    assert not load_model(path).training
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[:len(raw) // 2])
    with pytest.raises(ModelError, match=r"trunc.pt: corrupt or truncated"):
        load_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(ModelError, match=r"junk.pt: corrupt or truncated"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "missing.pt")
    # a training run's folder: its model.pt, or a message pointing at the checkpoint
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ModelError, match=r"run: a folder without model.pt or checkpoint.pt: "
                                          r"not a training run's folder"):
        load_model(run)
    (run / "checkpoint.pt").write_bytes(b"a run in progress")
    with pytest.raises(ModelError, match=r"run: a folder without model.pt \(is its training "
                                          r"still running\? .*checkpoint.pt holds the latest"):
        load_model(run)
    save_checkpoint(run / "model.pt", model)
    assert load_model(run).config == model.config
    # a state dict whose shapes disagree with its own config names the parameter
    data = torch.load(path, weights_only=True)
    data["model"]["depth_head.conv.weight"] = torch.zeros(1, 2, 3, 3)
    torch.save(data, tmp_path / "shape.pt")
    with pytest.raises(ModelError, match="depth_head.conv.weight"):
        load_checkpoint(tmp_path / "shape.pt")


def test_checkpoints_never_unpickle_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))
    torch.save({"format": "scenecode-graph/1", "config": {}, "model": {}, "x": Evil()},
               tmp_path / "evil.pt")
    with pytest.raises(ModelError, match="corrupt or truncated"):
        load_checkpoint(tmp_path / "evil.pt")


def test_losses_match_the_paper_formulas():
    pred = torch.tensor([[[0.5, 0.2]]])
    target = torch.tensor([[[0.3, 0.9]]])
    b = torch.tensor([[[0.1, 0.5]]])
    valid = torch.tensor([[[True, False]]])
    assert proximity_l1_uncertainty(pred, target, b, valid).item() == pytest.approx(
        0.2 / 0.1 + np.log(0.1), rel=1e-6)
    logits = torch.tensor([[[[2.0, 0.0]], [[0.0, 5.0]]]])  # B=1, C=2, H=1, W=2
    labels = torch.tensor([[[0, -1]]])
    assert masked_cross_entropy(logits, labels).item() == pytest.approx(
        np.log(1 + np.exp(-2.0)), rel=1e-6)
    assert kl_standard_normal(torch.zeros(2, 4), torch.zeros(2, 4)).item() == 0.0
    assert kl_standard_normal(torch.ones(1, 4), torch.zeros(1, 4)).item() == pytest.approx(2.0)
    # two images with 1 and 3 valid pixels: the mean is pooled over the batch's valid pixels
    # (each pixel weighs alike), not a mean of per-image means
    pred, target = torch.zeros(2, 1, 3), torch.tensor([[[1.0, 0, 0]], [[0.0, 0, 0]]])
    valid = torch.tensor([[[True, False, False]], [[True, True, True]]])
    b = torch.ones(2, 1, 3)
    assert proximity_l1_uncertainty(pred, target, b, valid).item() == pytest.approx(0.25)


def test_total_loss_weights_the_terms_as_documented():
    """exp(-s) CE + s (Kendall) and beta KL / (H W), at s and beta away from 0 and 1, where a
    sign error or a dropped term shows."""
    from networks.losses import total_loss
    g = torch.Generator().manual_seed(3)
    b_, h, w, c, k = 2, 3, 4, 5, 6
    out = {"proximity": torch.rand(b_, h, w, generator=g),
           "uncertainty": 0.1 + torch.rand(b_, h, w, generator=g),
           "logits": torch.randn(b_, c, h, w, generator=g),
           "mu_d": torch.randn(b_, k, generator=g), "logvar_d": torch.randn(b_, k, generator=g),
           "mu_s": torch.randn(b_, k, generator=g), "logvar_s": torch.randn(b_, k, generator=g)}
    prox = torch.rand(b_, h, w, generator=g)
    valid = torch.rand(b_, h, w, generator=g) > 0.3
    labels = torch.randint(-1, c, (b_, h, w), generator=g)
    s, beta = torch.tensor(0.7), 0.3
    loss, parts = total_loss(out, prox, valid, labels, s, beta)
    # the terms by hand, in float64
    d = ((out["proximity"] - prox).abs() / out["uncertainty"] + out["uncertainty"].log())
    l_d = float(d[valid].double().mean())
    lp = torch.log_softmax(out["logits"].double(), 1)
    known = labels >= 0
    l_s = float(-lp.permute(0, 2, 3, 1)[known].gather(1, labels[known][:, None]).mean())

    def kl(mu, lv):
        mu, lv = mu.double(), lv.double()
        return float((0.5 * (mu ** 2 + lv.exp() - 1 - lv).sum(1)).mean())
    kl_term = (kl(out["mu_d"], out["logvar_d"]) + kl(out["mu_s"], out["logvar_s"])) / (h * w)
    expected = l_d + np.exp(-0.7) * l_s + 0.7 + beta * kl_term
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert (parts["depth"], parts["semantic"], parts["kl"]) == pytest.approx(
        (l_d, l_s, kl_term), rel=1e-5)


def test_kl_weight_schedule():
    from networks.config import TrainConfig
    cfg = TrainConfig()  # the paper's: 0 until epoch 2, then linear to 1 over 2 epochs
    assert [cfg.kl_beta(e) for e in (0.0, 1.99, 2.0, 3.0, 4.0, 4.5)] == [0, 0, 0, 0.5, 1, 1]
    assert TrainConfig(kl_ramp_epochs=0, kl_weight=0.3).kl_beta(2.0) == 0.3


def test_load_model_default_missing_gives_model_error(monkeypatch, tmp_path):
    import networks
    monkeypatch.setattr(networks, "DEFAULT_MODEL", tmp_path / "default.pt")
    with pytest.raises(ModelError, match="default.pt: model file not found"):
        networks.load_model()


def test_zero_code_weight_adds_the_zero_code_reconstruction(model):
    from networks.losses import total_loss
    frames = toy_frames(2, W, H, 0)
    rgb = torch.from_numpy(np.stack([f.rgb.transpose(2, 0, 1) for f in frames])).float()
    prox = torch.from_numpy(np.stack([2.0 / (2.0 + f.depth) for f in frames])).float()
    labels = torch.from_numpy(np.stack([f.labels.astype(np.int64) - 1 for f in frames]))
    valid = torch.ones_like(prox, dtype=torch.bool)
    out = model.forward_train(rgb, prox, labels, zero_code=True)
    base, parts = total_loss(out, prox, valid, labels, model.semantic_log_var, 0.0)
    both, parts2 = total_loss(out, prox, valid, labels, model.semantic_log_var, 0.0, 0.5)
    zero = model(rgb)  # the zero-code prediction, as the factors see it
    torch.testing.assert_close(out["proximity_zero"], zero["proximity"])
    extra = (proximity_l1_uncertainty(zero["proximity"], prox, zero["uncertainty"], valid)
             + torch.exp(-model.semantic_log_var) * masked_cross_entropy(zero["logits"], labels))
    assert both.item() == pytest.approx(base.item() + 0.5 * extra.item(), rel=1e-5)
    assert "depth_zero" in parts2 and "depth_zero" not in parts


def test_data_fingerprints_tell_data_sets_apart_and_forgive_the_last_bits():
    from networks.data import TensorData
    frames = toy_frames(3, W, H, seed=1)
    a = TensorData.from_frames(frames, W, H)
    fa = a.fingerprint()
    assert fa["images"] == 3 and TensorData.same_fingerprint(fa, a.fingerprint())
    b = TensorData.from_frames(toy_frames(3, W, H, seed=2), W, H)
    assert not TensorData.same_fingerprint(fa, b.fingerprint())
    nudged = dict(fa, rgb_sum=fa["rgb_sum"] * (1 + 1e-12))  # another machine's rounding
    assert TensorData.same_fingerprint(fa, nudged)
    assert not TensorData.same_fingerprint(fa, dict(fa, rgb_sum=fa["rgb_sum"] * (1 + 1e-6)))


def fixed_predictor(prox, logits):
    """A discriminative 'model' whose prediction is ``prox`` (BxHxW) and ``logits``."""
    from types import SimpleNamespace
    n, c, h, w = logits.shape

    class Fixed(torch.nn.Module):
        config = SimpleNamespace(width=w, height=h, code_size=0, num_classes=c, proximity_a=2.0)

        def __init__(self):
            super().__init__()
            self.p = torch.nn.Parameter(torch.zeros(1))

        def features(self, rgb):
            return None, None, None

        def decode(self, fd, fs, cd, cs, size):
            return prox, logits
    return Fixed()


def test_network_evaluation_miou_is_the_pooled_confusion_miou():
    from networks.data import TensorData
    from scenecode_graph import metrics as M
    g = torch.Generator().manual_seed(0)
    n, h, w, c = 2, 4, 5, 13
    labels = torch.randint(-1, 4, (n, h, w), generator=g)
    logits = torch.randn(n, c, h, w, generator=g)
    logits[:, 4:] -= 10  # predictions in classes 0..3 only
    data = TensorData(torch.zeros(n, 3, h, w), torch.full((n, h, w), 0.5),
                      torch.ones(n, h, w, dtype=torch.bool), labels.to(torch.int8))
    got = evaluate(fixed_predictor(torch.full((n, h, w), 0.5), logits), data)["discriminative"]
    cm = M.confusion_matrix((labels + 1).numpy(), (logits.argmax(1) + 1).numpy())
    assert got["miou"] == pytest.approx(M.mean_iou(cm), rel=1e-12)
    assert got["pixel_acc"] == pytest.approx(M.pixel_accuracy(cm), rel=1e-12)


@pytest.mark.parametrize("c", [2, 5, 13])
def test_network_evaluation_scores_any_class_count_as_label_fusion_does(c):
    """The training's evaluation and label fusion's metrics are one implementation: for a
    network of any class count the pooled scores are scenecode_graph.metrics' of the
    id-indexed confusion matrix (a class neither in ground truth nor predicted left out)."""
    from networks.data import TensorData
    from scenecode_graph import metrics as M
    g = torch.Generator().manual_seed(c)
    n, h, w = 3, 4, 6
    labels = torch.randint(-1, c, (n, h, w), generator=g)
    logits = torch.randn(n, c, h, w, generator=g)
    data = TensorData(torch.zeros(n, 3, h, w), torch.full((n, h, w), 0.5),
                      torch.ones(n, h, w, dtype=torch.bool), labels.to(torch.int8))
    got = evaluate(fixed_predictor(torch.full((n, h, w), 0.5), logits), data)["discriminative"]
    known = labels >= 0
    pred = logits.argmax(1)
    ious = []
    for k in range(c):  # IoU by its definition, class by class
        inter = int(((pred == k) & (labels == k)).sum())
        union = int((((pred == k) & known) | (labels == k)).sum())
        if union:
            ious.append(inter / union)
    assert got["miou"] == pytest.approx(np.mean(ious), rel=1e-12)
    assert got["pixel_acc"] == pytest.approx(
        float((pred[known] == labels[known]).double().mean()), rel=1e-12)
    cm = M.confusion_matrix((labels + 1).numpy(), (pred + 1).numpy(), num_classes=c)
    assert got["miou"] == pytest.approx(M.mean_iou(cm), rel=1e-12)


def test_network_evaluation_without_pixels_to_score_is_nan_not_zero():
    """A set with no known label and no valid depth has no score: NaN (null in JSON), not a
    0 % mIoU that reads as a result."""
    from networks.data import TensorData
    n, h, w, c = 2, 3, 4, 13
    data = TensorData(torch.zeros(n, 3, h, w), torch.full((n, h, w), 0.5),
                      torch.zeros(n, h, w, dtype=torch.bool),
                      torch.full((n, h, w), -1, dtype=torch.int8))
    got = evaluate(fixed_predictor(torch.full((n, h, w), 0.5), torch.randn(n, c, h, w)),
                   data)["discriminative"]
    assert all(np.isnan(got[k]) for k in ("miou", "pixel_acc", "depth_abs_rel", "proximity_l1"))


def test_network_evaluation_depth_metrics_pool_the_valid_pixels_only():
    from networks.data import TensorData
    g = torch.Generator().manual_seed(1)
    n, h, w = 2, 4, 5
    gt = 0.2 + 0.6 * torch.rand(n, h, w, generator=g)
    pred = 0.2 + 0.6 * torch.rand(n, h, w, generator=g)
    pred[0, 0, 0] = -0.5  # beyond the far limit: clipped as LinearDecoding.depth clips it
    valid = torch.rand(n, h, w, generator=g) < 0.6
    valid[0, 0, 0] = True
    pred[~valid] = 1e6  # what the invalid pixels predict must not count
    data = TensorData(torch.zeros(n, 3, h, w), gt, valid, torch.zeros(n, h, w, dtype=torch.int8))
    got = evaluate(fixed_predictor(pred, torch.zeros(n, 13, h, w)), data)["discriminative"]
    p, q = pred[valid].double().numpy(), gt[valid].double().numpy()
    depth = lambda x: 2.0 * (1 - x) / x  # noqa: E731  (a = 2 m)
    from scenecode_graph.linear_decoding import MIN_PROXIMITY
    expected = np.mean(np.abs(depth(np.clip(p, MIN_PROXIMITY, 1)) - depth(q)) / depth(q))
    assert got["depth_abs_rel"] == pytest.approx(expected, rel=1e-12)
    assert got["proximity_l1"] == pytest.approx(np.mean(np.abs(p - q)), rel=1e-12)


def test_flip_moves_targets_with_the_image():
    from networks.data import augment
    b, h, w = 8, 3, 6
    u = torch.arange(w, dtype=torch.float32).expand(b, h, w)
    rgb = (u / w)[:, None].repeat(1, 3, 1, 1)
    prox, valid, labels = u / w, u < 3, u.long()
    out = augment(rgb, prox, valid, labels, torch.Generator().manual_seed(1), True, 0.0)
    r, p, v, lab = out
    flipped = r[:, 0, 0, 0] > 0
    assert 0 < flipped.sum() < b
    np.testing.assert_allclose(r[:, 0], p)
    assert torch.equal(lab.float() / w, p) and torch.equal(v, lab < 3)


def test_jitter_changes_each_image_alone_and_never_the_targets():
    from networks.data import augment
    b, h, w = 6, 4, 5
    rgb = torch.linspace(0.1, 0.9, 3 * h * w).reshape(1, 3, h, w).repeat(b, 1, 1, 1)
    prox, valid = torch.full((b, h, w), 0.4), torch.ones(b, h, w, dtype=torch.bool)
    labels = torch.ones(b, h, w, dtype=torch.long)
    r, p, v, lab = augment(rgb, prox, valid, labels, torch.Generator().manual_seed(2), False,
                           0.5)
    assert torch.equal(p, prox) and torch.equal(v, valid) and torch.equal(lab, labels)
    assert r.min() >= 0 and r.max() <= 1
    # one contrast and brightness per image, so six different images from one
    assert len({tuple(x.flatten().tolist()) for x in r}) == b
    for x in r:  # each image is an affine map of its source, clamped: same order of pixels
        inner = (x > 0) & (x < 1)
        order = torch.argsort(rgb[0][inner])
        assert torch.all(torch.diff(x[inner][order]) >= -1e-7)
    same, *_ = augment(rgb, prox, valid, labels, torch.Generator().manual_seed(2), False, 0.0)
    assert torch.equal(same, rgb)


def test_training_codes_are_the_reparameterised_samples(model):
    frames = toy_frames(2, W, H, seed=3)
    from networks.data import TensorData
    rgb, prox, _, labels = TensorData.from_frames(frames, W, H).batch(torch.arange(2))
    noise = [torch.randn(2, 8, generator=torch.Generator().manual_seed(s)) for s in (4, 5)]
    with torch.no_grad():
        out = model(rgb, prox, labels, *noise, train=True)
        fd, fs, _ = model.features(rgb)
        cd = out["mu_d"] + torch.exp(0.5 * out["logvar_d"]) * noise[0]  # std = exp(logvar / 2)
        cs = out["mu_s"] + torch.exp(0.5 * out["logvar_s"]) * noise[1]
        want_p, want_s = model.decode(fd, fs, cd, cs, rgb.shape[-2:])
        means = model(rgb, prox, labels, train=True)  # no noise: the means
        mean_p, _ = model.decode(fd, fs, out["mu_d"], out["mu_s"], rgb.shape[-2:])
    torch.testing.assert_close(out["proximity"], want_p)
    torch.testing.assert_close(out["logits"], want_s)
    torch.testing.assert_close(means["proximity"], mean_p)
    assert (out["proximity"] - mean_p).abs().max() > 1e-4  # the noise moved it


def test_each_training_step_uses_the_kl_weight_of_its_place_in_the_schedule():
    from networks.config import TrainConfig
    from networks.data import TensorData
    from networks.training import Trainer
    data = TensorData.from_frames(toy_frames(8, W, H, seed=4), W, H)
    cfg = TrainConfig(epochs=3, batch_size=2, kl_start_epoch=0.5, kl_ramp_epochs=1.0)
    net = NetworkConfig(width=W, height=H, code_size=4, decoder_width=8, recognition_width=4)
    trainer = Trainer(net, cfg, data)
    assert trainer.steps_per_epoch == 4
    seen = []
    for epoch, step in ((0, 1), (0, 3), (1, 0), (1, 2)):
        trainer.epoch, trainer.step_in_epoch = epoch, step
        seen.append(trainer.train_step(torch.arange(2))["kl_beta"])
    # epochs 0.25, 0.75, 1.0, 1.5 of a ramp from 0.5 to 1.5
    assert seen == pytest.approx([0.0, 0.25, 0.5, 1.0])


@pytest.mark.parametrize("name, content", [("history.json", b"[1, 2]"),
                                           ("model.json", b'{"code_size": 8}'),
                                           ("curves.png", b"\x89PNG\r\n\x1a\n" + bytes(40))],
                         ids=["history", "config", "plot"])
def test_a_model_path_to_another_kind_of_file_says_it_is_no_checkpoint(tmp_path, name, content):
    """--model pointing at a run's JSON or plot: the message says the file is no checkpoint and
    what a model is, not that the JSON is a bad config, nor torch's advice to unpickle it."""
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ModelError) as exc:
        load_model(path)
    message = str(exc.value)
    assert message.startswith(str(path)) and "no checkpoint at all" in message
    assert "model.pt" in message and "weights_only" not in message
