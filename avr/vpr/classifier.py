"""Visual place classifier: a VGG-style flax CNN trained with optax; its softmax output is the PDV.

`VGG(cfg)` builds the VGG family from a layer list (numbers are conv widths before scaling by
width / 64, "M" is 2x2 max-pooling). "vgg16" is Simonyan & Zisserman's configuration D
(13 conv 3x3 + 3 dense, 64..512 channels, 4096-wide dense layers) as used by the paper at
256 x 256 input; `width` scales every conv width (width=64 is the original) and `dense` the
dense layers, so a small CPU default keeps the architecture and shrinks the numbers. An optional
BatchNorm after every conv (VGG16-BN) makes training from scratch reliable at small widths.

Pure functions: `init_classifier(cfg, key) -> Classifier state`, `train_classifier(cfg, images,
labels, key) -> (state, history)`, `predict_pdv(state, images) -> [N, K]`, and msgpack
checkpoints via flax.serialization (`save_checkpoint` / `load_checkpoint`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import serialization, struct

ARCHS = {
    # VGG-style CPU default: the first three VGG blocks with one conv each.
    "vgg_tiny": (64, "M", 128, "M", 256, "M"),
    "vgg11": (64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"),
    "vgg13": (64, 64, "M", 128, 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M"),
    "vgg16": (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
              512, 512, 512, "M"),
}


@dataclass(frozen=True)
class ClassifierConfig:
    arch: str = "vgg_tiny"      # "vgg16" is the paper's network
    width: int = 8              # conv width of the first block (64 = original VGG)
    dense: int = 64             # width of the two hidden dense layers (4096 = original VGG)
    input_size: int = 32        # images are resized to input_size x input_size (paper: 256)
    batch_norm: bool = True
    dropout: float = 0.3        # before each hidden dense layer, as in VGG
    num_classes: int = 4
    epochs: int = 10
    batch_size: int = 64
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    augment_shift: int = 3      # random translation (pixels) and brightness jitter in training
    augment_brightness: float = 0.25


class VGG(nn.Module):
    layers: tuple
    width: int
    dense: int
    num_classes: int
    batch_norm: bool
    dropout: float

    @nn.compact
    def __call__(self, x, train: bool = False):          # x [N, H, W, 3] float in [0, 1]
        x = (x - 0.5) / 0.25
        for item in self.layers:
            if item == "M":
                if x.shape[1] >= 2:                        # small inputs: stop pooling at 1x1
                    x = nn.max_pool(x, (2, 2), strides=(2, 2))
                continue
            feats = max(1, int(round(item * self.width / 64)))
            x = nn.Conv(feats, (3, 3), padding="SAME", use_bias=not self.batch_norm)(x)
            if self.batch_norm:
                x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
            x = nn.relu(x)
        x = x.reshape((x.shape[0], -1))
        for _ in range(2):
            x = nn.Dropout(self.dropout, deterministic=not train)(x)
            x = nn.relu(nn.Dense(self.dense)(x))
        return nn.Dense(self.num_classes)(x)               # logits [N, K]


def make_network(cfg: ClassifierConfig) -> VGG:
    if cfg.arch not in ARCHS:
        raise ValueError(f"classifier.arch: unknown architecture {cfg.arch!r}; known: {sorted(ARCHS)}")
    return VGG(ARCHS[cfg.arch], cfg.width, cfg.dense, cfg.num_classes, cfg.batch_norm, cfg.dropout)


@struct.dataclass
class Classifier:
    params: dict
    batch_stats: dict
    cfg: ClassifierConfig = struct.field(pytree_node=False)


def preprocess(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 [N, H, W, 3] -> float32 [N, size, size, 3] in [0, 1] (area resize on the host)."""
    import cv2
    images = np.asarray(images)
    if images.shape[1:3] != (size, size):
        images = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
                           for im in images])
    return images.astype(np.float32) / 255.0


def init_classifier(cfg: ClassifierConfig, key) -> Classifier:
    net = make_network(cfg)
    dummy = jnp.zeros((1, cfg.input_size, cfg.input_size, 3), jnp.float32)
    variables = net.init({"params": key}, dummy, train=False)
    return Classifier(variables["params"], variables.get("batch_stats", {}), cfg)


def _augment(key, x, cfg: ClassifierConfig):
    """Random translation (wrap-free: edge padding) and brightness/contrast jitter. x [N, S, S, 3]."""
    k1, k2, k3 = jax.random.split(key, 3)
    n, s = x.shape[0], x.shape[1]
    p = cfg.augment_shift
    if p > 0:
        padded = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)), mode="edge")
        offs = jax.random.randint(k1, (n, 2), 0, 2 * p + 1)
        x = jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (s, s, 3)))(
            padded, offs)
    gain = 1.0 + cfg.augment_brightness * jax.random.normal(k2, (n, 1, 1, 1))
    tint = 1.0 + 0.5 * cfg.augment_brightness * jax.random.normal(k3, (n, 1, 1, 3))
    return jnp.clip(x * gain * tint, 0.0, 1.0)


def train_classifier(cfg: ClassifierConfig, images: np.ndarray, labels: np.ndarray, key,
                     progress: Optional[Callable[[dict], None]] = None):
    """Train on float images [N, S, S, 3] (preprocessed) with int labels [N].

    Returns (Classifier, history) with history a list of dicts(epoch, loss, accuracy) per epoch
    (training loss and accuracy on the augmented batches).
    """
    images = jnp.asarray(images, jnp.float32)
    labels = jnp.asarray(labels, jnp.int32)
    n = images.shape[0]
    if n == 0:
        raise ValueError("train_classifier: no training images")
    net = make_network(cfg)
    key, init_key = jax.random.split(key)
    state = init_classifier(cfg, init_key)
    steps_per_epoch = max(1, n // cfg.batch_size)
    schedule = optax.cosine_decay_schedule(cfg.learning_rate, cfg.epochs * steps_per_epoch)
    tx = optax.adamw(schedule, weight_decay=cfg.weight_decay)
    opt_state = tx.init(state.params)
    batch = min(cfg.batch_size, n)

    def loss_fn(params, batch_stats, x, y, dkey):
        variables = {"params": params}
        if cfg.batch_norm:
            variables["batch_stats"] = batch_stats
            logits, upd = net.apply(variables, x, train=True, rngs={"dropout": dkey},
                                    mutable=["batch_stats"])
            new_stats = upd["batch_stats"]
        else:
            logits = net.apply(variables, x, train=True, rngs={"dropout": dkey})
            new_stats = batch_stats
        loss = optax.softmax_cross_entropy_with_integer_labels(logits, y).mean()
        return loss, (new_stats, (logits.argmax(-1) == y).mean())

    @jax.jit
    def epoch(carry, key):
        params, batch_stats, opt_state = carry
        kperm, kstep = jax.random.split(key)
        perm = jax.random.permutation(kperm, n)[: steps_per_epoch * batch].reshape(-1, batch)

        def step(carry, inp):
            params, batch_stats, opt_state = carry
            idx, skey = inp
            ka, kd = jax.random.split(skey)
            x = _augment(ka, images[idx], cfg)
            (loss, (batch_stats, acc)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, batch_stats, x, labels[idx], kd)
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state), (loss, acc)

        keys = jax.random.split(kstep, perm.shape[0])
        carry, (loss, acc) = jax.lax.scan(step, (params, batch_stats, opt_state), (perm, keys))
        return carry, (loss.mean(), acc.mean())

    carry = (state.params, state.batch_stats, opt_state)
    history = []
    for e in range(cfg.epochs):
        key, sub = jax.random.split(key)
        carry, (loss, acc) = epoch(carry, sub)
        history.append({"epoch": e + 1, "loss": float(loss), "accuracy": float(acc)})
        if progress is not None:
            progress(history[-1])
    return Classifier(carry[0], carry[1], cfg), history


def predict_pdv(state: Classifier, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """PDVs (softmax over K) of float images [N, S, S, 3] -> [N, K] float32."""
    net = make_network(state.cfg)
    variables = {"params": state.params}
    if state.cfg.batch_norm:
        variables["batch_stats"] = state.batch_stats

    @jax.jit
    def run(x):
        return jax.nn.softmax(net.apply(variables, x, train=False), axis=-1)

    images = np.asarray(images, np.float32)
    n = images.shape[0]
    out = []
    for i in range(0, n, batch_size):
        chunk = images[i:i + batch_size]
        m = chunk.shape[0]
        if n > batch_size and m < batch_size:      # one compiled shape for every chunk
            chunk = np.concatenate([chunk, np.zeros((batch_size - m,) + chunk.shape[1:], chunk.dtype)])
        out.append(np.asarray(run(chunk))[:m])
    return np.concatenate(out)


def save_checkpoint(state: Classifier, path) -> None:
    """flax.serialization msgpack of {params, batch_stats}."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(serialization.to_bytes(
        {"params": state.params, "batch_stats": state.batch_stats}))


def load_checkpoint(cfg: ClassifierConfig, path) -> Classifier:
    """Restore a checkpoint written by save_checkpoint for the same architecture config."""
    template = init_classifier(cfg, jax.random.PRNGKey(0))
    data = Path(path).read_bytes()
    try:
        restored = serialization.from_bytes(
            {"params": template.params, "batch_stats": template.batch_stats}, data)
    except (ValueError, KeyError) as err:
        raise ValueError(f"{path}: checkpoint does not match classifier config {cfg}: {err}") from None
    # from_bytes does not check array shapes: compare every leaf with the template.
    want = jax.tree_util.tree_leaves_with_path({"params": template.params, "batch_stats": template.batch_stats})
    got = jax.tree_util.tree_leaves(restored)
    for (kp, w), g in zip(want, got):
        if np.shape(w) != np.shape(g):
            raise ValueError(f"{path}: checkpoint does not match classifier config {cfg}: "
                             f"{jax.tree_util.keystr(kp)} has shape {np.shape(g)}, expected {np.shape(w)}")
    return Classifier(restored["params"], restored["batch_stats"], cfg)
