"""Paper 1 place classifier: trains on a tiny set; checkpoints restore the same PDVs."""
import jax
import numpy as np
import pytest

from avr.vpr.classifier import (ClassifierConfig, load_checkpoint, make_network, predict_pdv,
                                save_checkpoint, train_classifier)


def _data(n, rng):
    """4 classes of 8 x 8 images: a bright quadrant per class, plus noise."""
    y = rng.integers(0, 4, n)
    x = rng.uniform(0, 0.5, (n, 8, 8, 3)).astype(np.float32)
    for i, c in enumerate(y):
        r, q = divmod(int(c), 2)
        x[i, 4 * r:4 * r + 4, 4 * q:4 * q + 4] += 0.5
    return x, y


def test_trains_above_chance_and_checkpoints(tmp_path):
    rng = np.random.default_rng(0)
    xtr, ytr = _data(256, rng)
    xte, yte = _data(128, rng)
    cfg = ClassifierConfig(arch="vgg_tiny", width=8, dense=16, input_size=8, epochs=6,
                           batch_size=32, learning_rate=3e-3, augment_shift=0)
    state, hist = train_classifier(cfg, xtr, ytr, jax.random.PRNGKey(0))
    assert hist[-1]["loss"] < 0.7 * hist[0]["loss"]
    pdv = predict_pdv(state, xte)
    assert pdv.shape == (128, 4) and np.allclose(pdv.sum(1), 1, atol=1e-5)
    assert (pdv.argmax(1) == yte).mean() > 0.6            # chance is 0.25
    save_checkpoint(state, tmp_path / "c.msgpack")
    back = load_checkpoint(cfg, tmp_path / "c.msgpack")
    np.testing.assert_allclose(predict_pdv(back, xte), pdv, rtol=1e-6)
    with pytest.raises(ValueError, match="does not match"):
        load_checkpoint(ClassifierConfig(arch="vgg_tiny", width=16, dense=16, input_size=8),
                        tmp_path / "c.msgpack")


def test_vgg16_layout():
    cfg = ClassifierConfig(arch="vgg16", width=64, dense=4096, input_size=32, batch_norm=False)
    net = make_network(cfg)
    shapes = jax.eval_shape(lambda: net.init(jax.random.PRNGKey(0), np.zeros((1, 32, 32, 3), np.float32)))
    convs = [k for k in shapes["params"] if k.startswith("Conv")]
    dense = [k for k in shapes["params"] if k.startswith("Dense")]
    assert len(convs) == 13 and len(dense) == 3              # VGG16 = 13 conv + 3 FC
    widths = [shapes["params"][k]["kernel"].shape[-1] for k in sorted(convs, key=lambda s: int(s.split("_")[1]))]
    assert widths == [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]
    with pytest.raises(ValueError, match="classifier.arch"):
        make_network(ClassifierConfig(arch="vgg99"))
